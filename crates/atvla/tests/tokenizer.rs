//! π0 prompt format against the fixture produced by `scripts/golden/gen_tokenizer_fixture.py`
//! (LeRobot's processor rule through `transformers`, and openpi's rule), on a synthetic
//! PaliGemma-style `tokenizer.json`.

use std::path::Path;

use atvla::data::tokenizer::{PromptStyle, PromptTokenizer};

#[test]
fn prompts_match_lerobot_and_openpi_rules() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tokenizer");
    let exp: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("expected.json")).unwrap()).unwrap();
    let max_len = exp["max_length"].as_u64().unwrap() as usize;
    let cases = exp["cases"].as_array().unwrap();
    assert!(cases.len() >= 8);
    for (style, key) in [
        (PromptStyle::LeRobot, "lerobot"),
        (PromptStyle::OpenPi, "openpi"),
    ] {
        let tok = PromptTokenizer::from_file(&dir.join("tokenizer.json"), max_len, style).unwrap();
        for case in cases {
            let prompt = case["prompt"].as_str().unwrap();
            let want = &case[key];
            let ids: Vec<u32> = want["ids"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as u32)
                .collect();
            let mask: Vec<bool> = want["mask"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() != 0)
                .collect();
            let got = tok.encode(prompt).unwrap();
            assert_eq!(got.ids, ids, "{key} ids for {prompt:?}");
            assert_eq!(got.mask, mask, "{key} mask for {prompt:?}");
        }
    }
}

#[test]
fn missing_tokenizer_file_is_reported() {
    let e =
        PromptTokenizer::from_file(Path::new("no/such/tokenizer.json"), 48, PromptStyle::OpenPi)
            .err()
            .unwrap()
            .to_string();
    assert!(e.contains("no/such/tokenizer.json"), "{e}");
}
