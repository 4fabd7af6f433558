//! Prompt tokenization in π0's format through a `tokenizer.json` (HF `tokenizers`).
//!
//! openpi (`tokenizer.py`): clean the text (strip, `_` → space, `\n` → space), then
//! `[BOS] + encode(cleaned) + encode("\n")`, right-pad with id 0 (mask false) to `max_len`,
//! truncate when longer. LeRobot (`processor_pi0.py`): append `"\n"` unless present, encode with
//! the tokenizer's own special tokens (BOS from its post-processor), pad/truncate to `max_len`;
//! it does not clean the text.

use std::path::Path;

use tokenizers::Tokenizer;

use crate::error::{Error, Result};

pub const BOS_ID: u32 = 2;
pub const PAD_ID: u32 = 0;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum PromptStyle {
    /// openpi's cleaning and split encoding (the default: openpi clients and checkpoints).
    #[default]
    OpenPi,
    /// LeRobot's `task + "\n"` through the tokenizer's own template.
    LeRobot,
}

/// Token ids and validity mask of one prompt, both `max_len` long.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenizedPrompt {
    pub ids: Vec<u32>,
    pub mask: Vec<bool>,
    /// True when the prompt was longer than `max_len` and cut.
    pub truncated: bool,
}

pub struct PromptTokenizer {
    tok: Tokenizer,
    pub max_len: usize,
    pub style: PromptStyle,
}

/// openpi's text cleaning.
pub fn clean_prompt(text: &str) -> String {
    text.trim().replace(['_', '\n'], " ")
}

impl PromptTokenizer {
    pub fn from_file(path: &Path, max_len: usize, style: PromptStyle) -> Result<Self> {
        let tok = Tokenizer::from_file(path)
            .map_err(|e| Error::Tokenizer(format!("{}: {e}", path.display())))?;
        Self::new(tok, max_len, style)
    }

    /// The tokenizer of a `tokenizer.json` held in memory (an embedded one).
    pub fn from_bytes(json: &[u8], max_len: usize, style: PromptStyle) -> Result<Self> {
        let tok = Tokenizer::from_bytes(json)
            .map_err(|e| Error::Tokenizer(format!("tokenizer.json: {e}")))?;
        Self::new(tok, max_len, style)
    }

    fn new(tok: Tokenizer, max_len: usize, style: PromptStyle) -> Result<Self> {
        if max_len == 0 {
            return Err(Error::config("max_token_len must be positive"));
        }
        Ok(Self {
            tok,
            max_len,
            style,
        })
    }

    fn encode_raw(&self, text: &str, special: bool) -> Result<Vec<u32>> {
        Ok(self
            .tok
            .encode(text, special)
            .map_err(|e| Error::Tokenizer(format!("cannot encode {text:?}: {e}")))?
            .get_ids()
            .to_vec())
    }

    pub fn encode(&self, prompt: &str) -> Result<TokenizedPrompt> {
        let mut ids = match self.style {
            PromptStyle::OpenPi => {
                let mut ids = vec![BOS_ID];
                ids.extend(self.encode_raw(&clean_prompt(prompt), false)?);
                ids.extend(self.encode_raw("\n", false)?);
                ids
            }
            PromptStyle::LeRobot => {
                let text = if prompt.ends_with('\n') {
                    prompt.to_string()
                } else {
                    format!("{prompt}\n")
                };
                let mut ids = self.encode_raw(&text, true)?;
                if ids.first() != Some(&BOS_ID) {
                    ids.insert(0, BOS_ID);
                }
                ids
            }
        };
        let truncated = ids.len() > self.max_len;
        if truncated {
            tracing::warn!(
                len = ids.len(),
                max = self.max_len,
                "prompt longer than max_token_len; truncating"
            );
            ids.truncate(self.max_len);
        }
        let n = ids.len();
        let mut mask = vec![true; n];
        ids.resize(self.max_len, PAD_ID);
        mask.resize(self.max_len, false);
        Ok(TokenizedPrompt {
            ids,
            mask,
            truncated,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cleaning() {
        assert_eq!(clean_prompt("  pick_up the\nbowl "), "pick up the bowl");
    }
}
