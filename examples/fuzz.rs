//! Long fuzz runs: `cargo run --release --example fuzz -- TARGET [EXECS] [SECONDS] [SEED]`
//! (TARGET: model_file, request, cd_request, torch_zip, hydra_config, or `init` to write
//! the generated seeds into fuzz/corpus). Mutates the corpus, catches
//! panics, flags executions over 10 s as hangs, saves findings to
//! fuzz/crashes/, and prints one JSON line of counts. An unknown target or a
//! bad number prints the usage and exits with status 2.

use scoreflow::fuzz::{self, Mutator};
use scoreflow::{Gpu, Model};
use std::path::Path;
use std::time::{Duration, Instant};

fn small_beso() -> Vec<u8> {
    let cfg = scoreflow::model::beso_gpt::BesoGptConfig {
        obs_dim: 3,
        action_dim: 2,
        embed_dim: 8,
        n_layers: 1,
        n_heads: 2,
        obs_seq_len: 2,
        goal_seq_len: 1,
        linear_output: true,
    };
    let (meta, tensors) = scoreflow::model::beso_gpt::random_model(&cfg, 3);
    scoreflow::weights::model_bytes(&meta, &tensors).unwrap()
}

/// What a run was asked to do.
#[derive(Debug, PartialEq)]
pub enum Command {
    /// Write the generated seeds into fuzz/corpus.
    Init,
    Run {
        target: String,
        execs: u64,
        seconds: f64,
        seed: u64,
    },
}

pub fn usage() -> String {
    format!(
        "usage: cargo run --release --example fuzz -- TARGET [EXECS] [SECONDS] [SEED]\n  \
         TARGET: {}, or `init` (write the generated seeds into fuzz/corpus)\n  \
         EXECS: executions, a positive integer (default 1000000)\n  \
         SECONDS: time limit, a positive number (default 1800)\n  \
         SEED: mutator seed, an integer, decimal or 0x-hex (default 0x5EED)",
        fuzz::TARGETS.join(", ")
    )
}

/// The command line, or what is wrong with it: a typo must not start a
/// million runs of the default, nor panic on a missing corpus folder.
pub fn parse_args(args: &[String]) -> Result<Command, String> {
    let Some(target) = args.first().map(String::as_str) else {
        return Err("TARGET is missing".into());
    };
    if target == "init" {
        if args.len() > 1 {
            return Err(format!("`init` takes no arguments, got {:?}", &args[1..]));
        }
        return Ok(Command::Init);
    }
    if !fuzz::TARGETS.contains(&target) {
        return Err(format!("unknown target `{target}`"));
    }
    if args.len() > 4 {
        return Err(format!("too many arguments: {:?}", &args[4..]));
    }
    let execs = match args.get(1) {
        None => 1_000_000,
        Some(v) => match v.parse::<u64>() {
            Ok(n) if n > 0 => n,
            _ => return Err(format!("EXECS is `{v}`: expected a positive integer")),
        },
    };
    let seconds = match args.get(2) {
        None => 1800.0,
        Some(v) => match v.parse::<f64>() {
            Ok(s) if s.is_finite() && s > 0.0 => s,
            _ => return Err(format!("SECONDS is `{v}`: expected a positive number")),
        },
    };
    let seed = match args.get(3) {
        None => 0x5EED,
        Some(v) => {
            let parsed = match v.strip_prefix("0x").or_else(|| v.strip_prefix("0X")) {
                Some(hex) => u64::from_str_radix(hex, 16),
                None => v.parse(),
            };
            parsed.map_err(|_| format!("SEED is `{v}`: expected an integer (decimal or 0x-hex)"))?
        }
    };
    Ok(Command::Run {
        target: target.to_string(),
        execs,
        seconds,
        seed,
    })
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "-h" || a == "--help") {
        println!("{}", usage());
        return;
    }
    let fail = |why: String| -> ! {
        eprintln!("error: {why}\n{}", usage());
        std::process::exit(2)
    };
    let corpus = Path::new("fuzz/corpus");
    let (target, execs, seconds, seed) = match parse_args(&args) {
        Ok(Command::Init) => {
            std::fs::write(
                corpus.join("model_file/small_beso.safetensors"),
                small_beso(),
            )
            .unwrap();
            return;
        }
        Ok(Command::Run {
            target,
            execs,
            seconds,
            seed,
        }) => (target, execs, seconds, seed),
        Err(why) => fail(why),
    };
    let target = target.as_str();
    let dir = corpus.join(target);
    let seeds: Vec<Vec<u8>> = match std::fs::read_dir(&dir) {
        Ok(entries) => entries
            .map(|e| std::fs::read(e.unwrap().path()).unwrap())
            .collect(),
        Err(e) => fail(format!(
            "cannot read the corpus {} ({e}); run from the repository root",
            dir.display()
        )),
    };
    if seeds.is_empty() {
        fail(format!("the corpus {} is empty", dir.display()));
    }
    let gpu = Gpu::new().expect("a GPU adapter");
    let model = Model::open(
        gpu.clone(),
        corpus.join("model_file/small_beso.safetensors"),
    )
    .unwrap();
    let cd_models = fuzz::cd_models(&gpu);
    std::panic::set_hook(Box::new(|_| {}));
    let mut m = Mutator::new(seed);
    let (mut n, mut crashes, mut hangs, mut slowest) = (0u64, 0u64, 0u64, Duration::ZERO);
    let mut accepted = 0u64;
    let start = Instant::now();
    while n < execs && start.elapsed().as_secs_f64() < seconds {
        let seed = &seeds[(m.next_u64() % seeds.len() as u64) as usize];
        let input = m.mutate(seed);
        let t0 = Instant::now();
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| match target {
            "model_file" => fuzz::model_file(&gpu, &input),
            "request" => fuzz::request(&model, &input),
            "cd_request" => fuzz::cd_request(&cd_models, &input),
            "torch_zip" => fuzz::torch_zip(&input),
            "hydra_config" => fuzz::hydra_config(&input),
            other => unreachable!("parse_args admits only fuzz::TARGETS, not {other}"),
        }));
        // Inputs that parsed (or loaded, or sampled): mutations that still
        // reach the deeper code.
        accepted += u64::from(matches!(r, Ok(true)));
        let dt = t0.elapsed();
        slowest = slowest.max(dt);
        if r.is_err() || dt > Duration::from_secs(10) {
            if r.is_err() {
                crashes += 1
            } else {
                hangs += 1
            }
            std::fs::create_dir_all("fuzz/crashes").unwrap();
            std::fs::write(format!("fuzz/crashes/{target}-{n}"), &input).unwrap();
        }
        n += 1;
    }
    println!(
        "{{\"target\":\"{target}\",\"executions\":{n},\"seconds\":{:.1},\"crashes\":{crashes},\"hangs\":{hangs},\"slowest_s\":{:.4},\"accepted\":{accepted}}}",
        start.elapsed().as_secs_f64(),
        slowest.as_secs_f64()
    );
}
