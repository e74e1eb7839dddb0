//! Every WGSL file parses and validates with naga (no GPU needed).

use std::path::Path;

/// `// @needs a.wgsl b.wgsl` on the first line: the engine builds this file
/// after those (gpu/gemm.rs, gpu/kernels.rs), so validate them together. A
/// needed file may need another in turn (linear_sg8 <- linear_epilogue <-
/// activations).
fn with_needs(dir: &Path, src: &str) -> String {
    let mut out = String::new();
    if let Some(needed) = src
        .lines()
        .next()
        .and_then(|l| l.strip_prefix("// @needs "))
    {
        for name in needed
            .split_whitespace()
            .take_while(|w| w.ends_with(".wgsl"))
        {
            out += &with_needs(dir, &std::fs::read_to_string(dir.join(name)).unwrap());
        }
    }
    out + src
}

#[test]
fn every_wgsl_file_validates() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("wgsl") {
            continue;
        }
        let src = with_needs(&dir, &std::fs::read_to_string(&path).unwrap());
        let module = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{}: {}", path.display(), e.emit_to_string(&src)));
        n += 1;
    }
    // Every file the engine embeds is one of them.
    assert!(
        n >= scoreflow::gpu::SHADERS.len(),
        "only {n} shaders found in {}",
        dir.display()
    );
    for (name, _) in scoreflow::gpu::SHADERS {
        assert!(
            dir.join(name).exists(),
            "{name} is embedded but not in shaders/"
        );
    }
}
