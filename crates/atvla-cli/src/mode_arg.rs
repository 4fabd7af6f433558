//! `--mode`: the one [`Mode`] of `atvla-types`, parsed with the subset a command offers (clap's
//! `ValueEnum` cannot be derived for a type of another crate, and `serve` and `eval offline` do
//! not offer every variant).

use std::ffi::OsStr;

use atvla_types::Mode;
use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};

/// Parses a mode among `self.0`; its possible values (and their one-line help) are what `--help`
/// lists and what a typo's suggestion is drawn from.
#[derive(Clone, Copy, Debug)]
pub struct ModeParser(&'static [Mode]);

/// Every variant (the embedded demo: `external-crop` crops at the oracle box).
pub const ALL_MODES: ModeParser = ModeParser(&Mode::ALL);

/// The variants that need no box from the caller: the openpi protocol carries none, and offline
/// evaluation scores the policy's own crops.
pub const OWN_CROP_MODES: ModeParser = ModeParser(&[Mode::Pi0, Mode::Registers, Mode::Atvla]);

impl TypedValueParser for ModeParser {
    type Value = Mode;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<Mode, clap::Error> {
        let names = self.0.iter().map(|m| m.name());
        let name = PossibleValuesParser::new(names).parse_ref(cmd, arg, value)?;
        name.parse::<Mode>()
            .map_err(|e| clap::Error::raw(clap::error::ErrorKind::InvalidValue, e).with_cmd(cmd))
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = PossibleValue> + '_>> {
        Some(Box::new(
            self.0
                .iter()
                .map(|m| PossibleValue::new(m.name()).help(m.summary())),
        ))
    }
}

#[cfg(test)]
mod tests {
    use clap::Parser;

    use super::*;

    #[derive(Parser, Debug)]
    struct Args {
        #[arg(long, value_parser = OWN_CROP_MODES, default_value_t = Mode::Atvla)]
        mode: Mode,
        #[arg(long, value_parser = ALL_MODES, value_delimiter = ',')]
        modes: Vec<Mode>,
    }

    #[test]
    fn parses_the_offered_modes_and_refuses_the_others_by_name() {
        let a = Args::try_parse_from(["x"]).unwrap();
        assert_eq!(a.mode, Mode::Atvla);
        let a = Args::try_parse_from(["x", "--mode", "registers", "--modes", "pi0,external-crop"])
            .unwrap();
        assert_eq!(a.mode, Mode::Registers);
        assert_eq!(a.modes, [Mode::Pi0, Mode::ExternalCrop]);
        let e = Args::try_parse_from(["x", "--mode", "external-crop"])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("external-crop") && e.contains("[possible values: pi0, registers, atvla]"),
            "{e}"
        );
        let e = Args::try_parse_from(["x", "--mode", "atvlaa"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("tip: a similar value exists: 'atvla'"), "{e}");
    }
}
