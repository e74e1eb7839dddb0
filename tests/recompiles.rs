//! No shader is built again on a repeated call: `scripts/count_compiles.sh`
//! counts llvmpipe's shader builds (under gdb) in a 1-call and a 3-call
//! `scoreflow bench` of each model and fails when the 3-call run built more.
//! Mesa 22.3 recompiles a shader at every bind when its branches test
//! parameter values it can inline (docs/performance-log.md, "Shaders
//! compiled at every call"); these models cover every kernel family that
//! had such branches. Needs gdb and llvmpipe: `.ci/run` installs gdb and
//! sets SCOREFLOW_REQUIRE_GDB=1, which makes a count gdb could not take a
//! failure. Elsewhere (no gdb, no ptrace, a hardware adapter) the test
//! prints why (shown with --nocapture) and passes without counting.

mod common;
use common::*;
use std::process::Command;

#[test]
fn repeated_calls_build_no_shaders() {
    let required = std::env::var_os("SCOREFLOW_REQUIRE_GDB").is_some();
    if Command::new("gdb").arg("--version").output().is_err() {
        assert!(!required, "gdb is missing (.ci/run installs it)");
        println!("skipped: gdb is not installed");
        return;
    }
    let dir = scratch("recompiles");
    let model = |kind: &str, fixture: &str| {
        let out = dir.join(format!("{}.safetensors", fixture.replace('/', "_")));
        convert_cli(kind, &fixtures().join(fixture), &out);
        out
    };
    let cases = [
        (
            model("cleandiffuser", "cleandiffuser/edm_dit_small"),
            "1",
            vec![],
        ),
        (
            model("cleandiffuser", "cleandiffuser/dd_small"),
            "8",
            vec![],
        ),
        (
            model("cleandiffuser", "cleandiffuser/dbc_pearce_small"),
            "8",
            vec![],
        ),
        (
            model("cleandiffuser", "cleandiffuser/dp_chiunet_small"),
            "8",
            vec![],
        ),
        (model("dd", "decision_diffuser/odd"), "3", vec![]),
        (
            model("beso", "beso/tiny"),
            "2",
            vec![
                "--guidance",
                "1.25",
                "--sampler",
                "dpmpp_2m_sde",
                "--steps",
                "4",
            ],
        ),
    ];
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/count_compiles.sh");
    for (path, batch, extra) in cases {
        let out = Command::new("bash")
            .arg(script)
            .arg(&path)
            .args(["--batch", batch])
            .args(&extra)
            .env("SCOREFLOW_BIN", env!("CARGO_BIN_EXE_scoreflow"))
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).into_owned()
            + &String::from_utf8_lossy(&out.stderr);
        println!("{}", text.trim());
        // 2: gdb counted nothing (no ptrace, or the adapter is not llvmpipe).
        if out.status.code() == Some(2) && !required {
            println!("skipped: gdb could not count: {text}");
            return;
        }
        assert!(
            out.status.success(),
            "{} --batch {batch} {extra:?}: {text}",
            path.display()
        );
    }
}
