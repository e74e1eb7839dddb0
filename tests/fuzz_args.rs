//! The long-run fuzz driver's command line (examples/fuzz.rs): an unknown
//! target or a bad count is a usage error, not a panic or a million runs of
//! the default.

#[path = "../examples/fuzz.rs"]
#[allow(dead_code)]
mod fuzz_example;

use fuzz_example::{parse_args, usage, Command};

fn parse(args: &[&str]) -> Result<Command, String> {
    parse_args(&args.iter().map(|a| a.to_string()).collect::<Vec<_>>())
}

#[test]
fn targets_and_counts_are_checked() {
    let e = parse(&["bogus", "10"]).unwrap_err();
    assert!(e.contains("unknown target `bogus`"), "{e}");
    for (args, part) in [
        (&["model_file", "abc"][..], "EXECS is `abc`"),
        (&["model_file", "0"], "EXECS is `0`"),
        (&["model_file", "-5"], "EXECS is `-5`"),
        (&["torch_zip", "10", "soon"], "SECONDS is `soon`"),
        (&["torch_zip", "10", "0"], "SECONDS is `0`"),
        (&["torch_zip", "10", "5", "0xZZ"], "SEED is `0xZZ`"),
        (
            &["torch_zip", "10", "5", "7", "extra"],
            "too many arguments",
        ),
        (&["init", "x"], "`init` takes no arguments"),
    ] {
        let e = parse(args).unwrap_err();
        assert!(e.contains(part), "{args:?}: {e}");
    }
    // The usage lists every target.
    for t in scoreflow::fuzz::TARGETS {
        assert!(usage().contains(t), "{}", usage());
    }

    assert_eq!(parse(&["init"]), Ok(Command::Init));
    assert_eq!(
        parse(&["request", "50", "2.5", "0x5eed"]),
        Ok(Command::Run {
            target: "request".into(),
            execs: 50,
            seconds: 2.5,
            seed: 0x5EED,
        })
    );
    // No target is a usage error, not a million runs of one.
    assert!(parse(&[]).unwrap_err().contains("TARGET is missing"));
    assert_eq!(
        parse(&["model_file"]),
        Ok(Command::Run {
            target: "model_file".into(),
            execs: 1_000_000,
            seconds: 1800.0,
            seed: 0x5EED,
        })
    );
    assert!(matches!(
        parse(&["hydra_config", "3", "1", "7"]),
        Ok(Command::Run { seed: 7, .. })
    ));
}
