//! The `scoreflow` command line (contract in README.md).

use clap::{Parser, Subcommand};
use scoreflow::diffusion::samplers::{SamplerOptions, SAMPLERS};
use scoreflow::diffusion::schedule::Schedule;
use scoreflow::weights::{read_safetensors, safetensors_bytes, Tensor};
use scoreflow::{Error, Gpu, Model, Result, SampleRequest, Settings};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// `println!` that returns a write error instead of panicking: a closed
/// pipe (`scoreflow info m --memory | head -1`) ends the command quietly.
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout(), $($arg)*).map_err(|source| Error::Write {
            path: PathBuf::from("stdout"),
            source,
        })?
    }};
}

#[derive(Parser)]
#[command(
    name = "scoreflow",
    version,
    about = "Diffusion-policy inference on any GPU (wgpu + WGSL)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

// Numeric options take negative values after a space (`--guidance -0.5`);
// the engine, not the parser, says which values are out of range.
#[derive(clap::Args, Clone, Debug, Default)]
struct SamplingArgs {
    /// Sampler (`scoreflow samplers`; upstream BESO's `dpm` and `ancestral`
    /// keys work too, but its `dpmpp_2m_sde` key is `dpmpp_sde` here);
    /// default: the model's.
    #[arg(long)]
    sampler: Option<String>,
    /// Noise schedule; default: the model's.
    #[arg(long)]
    schedule: Option<String>,
    /// Sampling steps; default: the model's.
    #[arg(long, allow_negative_numbers = true)]
    steps: Option<usize>,
    /// Lowest noise level of the schedule; default: the model's.
    #[arg(long, allow_negative_numbers = true)]
    sigma_min: Option<f32>,
    /// Highest noise level (and the drawn start's scale); default: the model's.
    #[arg(long, allow_negative_numbers = true)]
    sigma_max: Option<f32>,
    /// Karras schedule exponent.
    #[arg(long, allow_negative_numbers = true)]
    rho: Option<f32>,
    /// Classifier-free guidance lambda (1: conditional only, 0: unconditional).
    #[arg(long, allow_negative_numbers = true)]
    guidance: Option<f32>,
    /// Seed of the GPU noise generator (x_init and step noise when not given) [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    seed: Option<u64>,
    /// Churn of euler, heun and dpm_2 [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    s_churn: Option<f32>,
    /// Lowest sigma that churns [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    s_tmin: Option<f32>,
    /// Highest sigma that churns [default: inf].
    #[arg(long, allow_negative_numbers = true)]
    s_tmax: Option<f32>,
    /// Scale of the injected noise [default: 1].
    #[arg(long, allow_negative_numbers = true)]
    s_noise: Option<f32>,
    /// Ancestral noise factor [default: 1].
    #[arg(long, allow_negative_numbers = true)]
    eta: Option<f32>,
    /// Diffusion-X: extra denoising steps at the last noise level (legacy
    /// DDPM: `sample_x`'s extra_sample_steps at t = 0) [default: 0].
    #[arg(long, allow_negative_numbers = true)]
    extra_steps: Option<usize>,
    /// CleanDiffuser: upstream's `temperature`, the scale of the initial
    /// noise [default: the model file's, from its pipeline or model.json].
    #[arg(long, allow_negative_numbers = true)]
    temperature: Option<f32>,
    /// CleanDiffuser warm start: upstream's `warm_start_forward_level`, in
    /// (0, 1], how far the input's `warm_start_reference` (an earlier plan)
    /// is noised before it is denoised again.
    #[arg(long, allow_negative_numbers = true)]
    warm_start_level: Option<f64>,
    /// Split each sample call into submits of at most N dispatches, each
    /// waited for before the next (default: one submit per call); keeps
    /// every submit short where a GPU driver's watchdog resets long ones.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    dispatches_per_submit: Option<u64>,
}

impl SamplingArgs {
    /// Says so when --seed was given but the input supplies every draw
    /// (`what`): otherwise the flag would be silently without effect.
    fn warn_unused_seed(&self, what: &str) {
        if self.seed.is_some() {
            eprintln!("warning: --seed is not used: the input's {what} give every noise draw");
        }
    }

    fn settings(&self) -> Settings {
        let d = SamplerOptions::default();
        Settings {
            sampler: self.sampler.clone(),
            schedule: self.schedule.clone(),
            steps: self.steps,
            sigma_min: self.sigma_min,
            sigma_max: self.sigma_max,
            rho: self.rho,
            guidance: self.guidance,
            seed: self.seed.unwrap_or(0),
            options: SamplerOptions {
                s_churn: self.s_churn.unwrap_or(d.s_churn),
                s_tmin: self.s_tmin.unwrap_or(d.s_tmin),
                s_tmax: self.s_tmax.unwrap_or(d.s_tmax),
                s_noise: self.s_noise.unwrap_or(d.s_noise),
                eta: self.eta.unwrap_or(d.eta),
                extra_steps: self.extra_steps.unwrap_or(d.extra_steps),
            },
        }
    }

    fn apply_submits(&self, submits: &scoreflow::gpu::Submits) -> Result<()> {
        apply_submits(submits, self.dispatches_per_submit)
    }

    /// The sampling options given on the command line, by flag
    /// (`--dispatches-per-submit` applies to every model, so not here).
    fn given(&self) -> Vec<&'static str> {
        [
            ("--sampler", self.sampler.is_some()),
            ("--schedule", self.schedule.is_some()),
            ("--steps", self.steps.is_some()),
            ("--sigma-min", self.sigma_min.is_some()),
            ("--sigma-max", self.sigma_max.is_some()),
            ("--rho", self.rho.is_some()),
            ("--s-churn", self.s_churn.is_some()),
            ("--s-tmin", self.s_tmin.is_some()),
            ("--s-tmax", self.s_tmax.is_some()),
            ("--s-noise", self.s_noise.is_some()),
            ("--eta", self.eta.is_some()),
            ("--extra-steps", self.extra_steps.is_some()),
            ("--temperature", self.temperature.is_some()),
            ("--warm-start-level", self.warm_start_level.is_some()),
        ]
        .into_iter()
        .filter_map(|(flag, given)| given.then_some(flag))
        .collect()
    }
}

#[derive(Subcommand)]
enum Command {
    /// List the GPU adapters wgpu finds (SCOREFLOW_ADAPTER picks one by index or name).
    Adapters,
    /// Architecture, dimensions, parameter count and sampling defaults of a model file.
    Info {
        model: PathBuf,
        /// Also report the GPU memory a sample call allocates, per batch size.
        #[arg(long)]
        memory: bool,
    },
    /// Sample a model on the inputs in a safetensors file (BESO: obs, goal;
    /// Decision Diffuser: cond_obs, returns; CleanDiffuser: condition, prior,
    /// ...: README.md) and write the results (x0 and actions, or samples) to
    /// another.
    Sample {
        model: PathBuf,
        /// The input tensors (safetensors).
        #[arg(long)]
        input: PathBuf,
        /// Where the results go (safetensors; replaces only an earlier
        /// output; `-`: standard output, when that is not a terminal).
        #[arg(short, long)]
        output: PathBuf,
        #[command(flatten)]
        sampling: SamplingArgs,
    },
    /// Convert an upstream checkpoint folder into a scoreflow model file.
    Convert {
        /// Upstream family: beso, dd (Decision Diffuser) or cleandiffuser (every
        /// CleanDiffuser network of README.md: MLPs, DiT1d, ChiUNet1d, JannerUNet1d,
        /// ChiTransformer, PearceMlp).
        kind: String,
        /// The checkpoint folder (beso: model_state_dict.pth + .hydra/config.yaml;
        /// dd: checkpoint/state.pt or state_dict.safetensors, + config.json;
        /// cleandiffuser: model.json + state_dict.safetensors or diffusion_ckpt_latest.pt).
        checkpoint: PathBuf,
        #[arg(short, long)]
        output: PathBuf,
        /// Normaliser statistics (JSON or safetensors: obs_mean, obs_std, action_*).
        #[arg(long)]
        normalizer: Option<PathBuf>,
    },
    /// Every sampler with its network evaluations per step.
    Samplers,
    /// Time sample calls; one JSON object per line per setting.
    Bench {
        /// A model file, or a preset with random weights (kitchen, block_push,
        /// or a CleanDiffuser one of `synth`).
        model: String,
        /// Comma-separated batch sizes.
        #[arg(long, default_value = "1,64", allow_negative_numbers = true)]
        batch: String,
        /// Comma-separated guidance values [default: the model file's].
        #[arg(long, allow_negative_numbers = true)]
        guidance: Option<String>,
        /// The sampler (BESO) or CleanDiffuser solver [default: the model
        /// file's; the kitchen and block_push presets: ddim].
        #[arg(long)]
        sampler: Option<String>,
        /// Sampling steps [default: the model file's; the presets: 3].
        #[arg(long, allow_negative_numbers = true)]
        steps: Option<usize>,
        /// Measured calls: at least this many (1 or more)...
        #[arg(long, default_value_t = 5, allow_negative_numbers = true)]
        min_iters: usize,
        /// ...and until this many seconds have passed (then at most 1000
        /// calls, or --min-iters where that is more).
        #[arg(long, default_value_t = 2.0, allow_negative_numbers = true)]
        seconds: f64,
        /// Also time each kernel on the device (timestamp queries): adds
        /// `device_ms` and `kernel_ms` (per call, by kernel) to each line.
        #[arg(long)]
        profile: bool,
        /// Split each call into submits of at most N dispatches (as `sample`).
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
        dispatches_per_submit: Option<u64>,
    },
    /// Roll out the bundled policy on the point-mass task: success rate, mode
    /// split, time per action, and a picture of the trajectories.
    Demo {
        #[arg(long, default_value = "weights/demo.safetensors")]
        model: PathBuf,
        #[arg(long, default_value_t = 100, allow_negative_numbers = true)]
        episodes: usize,
        /// Print one JSON object instead of the summary.
        #[arg(long)]
        json: bool,
        /// Where to write the SVG picture of the trajectories [default:
        /// docs/demo.svg where a docs/ folder exists, as in the checkout,
        /// else demo.svg]
        #[arg(long)]
        svg: Option<PathBuf>,
        #[command(flatten)]
        sampling: SamplingArgs,
    },
    /// Write a model file with random weights at a published size.
    Synth {
        /// BESO: kitchen or block_push; CleanDiffuser DiT1d: dd_hopper or dp_pusht_dit; ChiUNet1d: dp_pusht_chiunet; PearceMlp: dbc_kitchen_pearce; JannerUNet1d: diffuser_hopper; ChiTransformer: dp_pusht_transformer.
        preset: String,
        #[arg(short, long)]
        output: PathBuf,
        #[arg(long, default_value_t = 0, allow_negative_numbers = true)]
        seed: u64,
    },
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        // The reader has what it wanted (`| head`).
        Err(Error::Write { source, .. }) if source.kind() == std::io::ErrorKind::BrokenPipe => {
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Adapters => {
            let list = scoreflow::gpu::list_adapters();
            if list.is_empty() {
                return Err(Error::NoAdapter("wgpu enumerated none".into()));
            }
            for a in list {
                say!("{a}");
            }
            Ok(())
        }
        Command::Info { model, memory } => info(&model, memory),
        Command::Sample {
            model,
            input,
            output,
            sampling,
        } => sample(&model, &input, &output, &sampling),
        Command::Convert {
            kind,
            checkpoint,
            output,
            normalizer,
        } => {
            let inputs: Vec<&Path> = std::iter::once(checkpoint.as_path())
                .chain(normalizer.as_deref())
                .collect();
            refuse_stdout(&output, "--output")?;
            refuse_overwrite(&output, &inputs)?;
            // A converter reads several files (state dict, configs, inverse
            // dynamics): none of those may be replaced.
            let inside = |p: &Path| -> Option<bool> {
                let dir = checkpoint.canonicalize().ok()?;
                Some(p.canonicalize().ok()?.starts_with(dir))
            };
            let why = if output.is_file() && inside(&output) == Some(true) {
                "a file of the checkpoint folder this command reads?"
            } else {
                "a checkpoint or config of the run?"
            };
            replaces_only_a_model(&output, why)?;
            scoreflow::convert::convert_main(&kind, &checkpoint, &output, normalizer.as_deref())?;
            say!("wrote {}", output.display());
            if kind == "beso" && normalizer.is_none() {
                // (A config that scales data needs the file and failed above.)
                eprintln!(
                    "warning: no --normalizer: the model's actions are not clipped, where \
                     upstream's Scaler clips them to the data's action_min/max x 1.1; give \
                     those two with --normalizer to match it"
                );
            }
            Ok(())
        }
        Command::Bench {
            model,
            batch,
            guidance,
            sampler,
            steps,
            min_iters,
            seconds,
            profile,
            dispatches_per_submit,
        } => {
            // The library's option names, as the flags that set them.
            (|| -> Result<()> {
                if !(1..=1_000_000).contains(&min_iters) {
                    return Err(Error::option(
                        "--min-iters",
                        format!("{min_iters}: expected 1 to 1000000 calls"),
                    ));
                }
                if !(seconds.is_finite() && (0.0..=86400.0).contains(&seconds)) {
                    return Err(Error::option(
                        "--seconds",
                        format!("{seconds}: expected 0 to 86400 seconds"),
                    ));
                }
                let batches = parse_list::<usize>("--batch", &batch)?;
                if batches.contains(&0) {
                    return Err(Error::option(
                        "--batch",
                        format!("{batch:?} holds a 0: expected batch sizes of 1 or more"),
                    ));
                }
                let is_preset = scoreflow::model::beso_gpt::preset(&model).is_some()
                    || scoreflow::cd::presets::PRESETS.contains(&model.as_str());
                if !is_preset && !Path::new(&model).exists() {
                    return Err(Error::option(
                        "MODEL",
                        format!(
                            "{model:?} is neither a file nor a preset: expected a model file or one \
                             of kitchen, block_push, {}",
                            scoreflow::cd::presets::PRESETS.join(", ")
                        ),
                    ));
                }
                let gpu = Gpu::new()?;
                // Read once; the architecture picks the model type.
                // A preset name gives random weights at its size (as `synth`).
                let preset = match scoreflow::model::beso_gpt::preset(&model) {
                    Some(cfg) => Some(scoreflow::model::beso_gpt::random_model(&cfg, 0)),
                    None => scoreflow::cd::presets::random_model(&model, 0),
                };
                let file = match preset {
                    Some((meta, tensors)) => {
                        let bytes = scoreflow::weights::model_bytes(&meta, &tensors)?;
                        scoreflow::weights::ModelFile::from_bytes(PathBuf::from(&model), &bytes)?
                    }
                    None => scoreflow::weights::ModelFile::open(&model)?,
                };
                let guidances = match &guidance {
                    Some(g) => parse_list::<f32>("--guidance", g)?,
                    None => vec![file.meta.diffusion.guidance],
                };
                let settings =
                    || (batches.iter()).flat_map(|&b| guidances.iter().map(move |&g| (b, g)));
                let arch = file.meta.architecture.as_str();
                if arch == scoreflow::dd::ARCHITECTURE {
                    // Upstream's planner always runs its N-step DDPM chain.
                    if let Some(name) = [
                        ("--sampler", sampler.is_some()),
                        ("--steps", steps.is_some()),
                    ]
                    .into_iter()
                    .find_map(|(n, given)| given.then_some(n))
                    {
                        return Err(scoreflow::Error::option(
                            name,
                            "is not used by a Decision Diffuser model, which always runs its \
                             N-step DDPM chain: leave it out",
                        ));
                    }
                    let dd = scoreflow::dd::DecisionDiffuser::from_file(gpu, &file)?;
                    apply_submits(dd.submits(), dispatches_per_submit)?;
                    for (b, g) in settings() {
                        let mut row =
                            scoreflow::bench::bench_dd(&dd, &model, b, g, 1, min_iters, 1000, seconds)?;
                        if profile {
                            add_profile(&mut row, scoreflow::bench::profile_dd(&dd, b, g, 5)?);
                        }
                        say!("{row}");
                    }
                    return Ok(());
                }
                if scoreflow::cd::ARCHITECTURES.contains(&arch) {
                    let cd = scoreflow::cd::CleanDiffuser::from_file(gpu, &file)?;
                    apply_submits(cd.submits(), dispatches_per_submit)?;
                    let solver = sampler
                        .as_deref()
                        .map(str::parse::<scoreflow::cd::sde::Solver>)
                        .transpose()
                        .map_err(as_flags)?;
                    let run = scoreflow::bench::CdRun { solver, steps };
                    for (b, g) in settings() {
                        let mut row = scoreflow::bench::bench_cd(
                            &cd, &model, b, g, run, 1, min_iters, 1000, seconds,
                        )?;
                        if profile {
                            add_profile(&mut row, scoreflow::bench::profile_cd(&cd, b, g, run, 5)?);
                        }
                        say!("{row}");
                    }
                    return Ok(());
                }
                let m = Model::from_file(gpu, &file)?;
                apply_submits(m.submits(), dispatches_per_submit)?;
                if let Some(name) = &sampler {
                    (name.parse::<scoreflow::diffusion::samplers::Sampler>()).map_err(as_flags)?;
                }
                for (b, g) in settings() {
                    let s = scoreflow::bench::BenchSetting {
                        batch: b,
                        guidance: g,
                        sampler: sampler.clone().unwrap_or_else(|| m.meta.diffusion.sampler.clone()),
                        steps: steps.unwrap_or(m.meta.diffusion.steps),
                    };
                    let mut row = scoreflow::bench::bench(&m, &model, &s, 2, min_iters, 1000, seconds)?;
                    if profile {
                        add_profile(&mut row, scoreflow::bench::profile(&m, &s, 5)?);
                    }
                    say!("{row}");
                }
                Ok(())
            })()
            .map_err(as_bench_flags)
        }
        Command::Demo {
            model,
            episodes,
            json,
            svg,
            sampling,
        } => demo(&model, episodes, json, svg.as_deref(), &sampling),
        Command::Synth {
            preset,
            output,
            seed,
        } => {
            let (meta, tensors) = match scoreflow::model::beso_gpt::preset(&preset) {
                Some(cfg) => scoreflow::model::beso_gpt::random_model(&cfg, seed),
                None => scoreflow::cd::presets::random_model(&preset, seed).ok_or_else(|| {
                    Error::option(
                        "PRESET",
                        format!(
                            "{preset:?}: expected kitchen, block_push, {}",
                            scoreflow::cd::presets::PRESETS.join(", ")
                        ),
                    )
                })?,
            };
            refuse_stdout(&output, "--output")?;
            replaces_only_a_model(&output, "another file of yours?")?;
            scoreflow::weights::write_model(&output, &meta, &tensors)?;
            say!("wrote {}", output.display());
            Ok(())
        }
        Command::Samplers => {
            say!(
                "{:<20} {:>12} {:>11} {:>11}  paper",
                "sampler",
                "evals/step",
                "stochastic",
                "noise/step"
            );
            for s in SAMPLERS {
                // Every two-evaluation sampler takes one Euler-like
                // evaluation on its last step (to sigma 0).
                let evals = match s.evals_per_step {
                    2 => "2 (1 last)".to_string(),
                    n => n.to_string(),
                };
                say!(
                    "{:<20} {:>12} {:>11} {:>11}  {}",
                    s.name,
                    evals,
                    if s.stochastic { "yes" } else { "no" },
                    s.draws_per_step,
                    s.paper
                );
            }
            say!(
                "noise/step: rows of sample's step_noise per step, [steps x noise/step, B, t, A] \
                 (drawn on the GPU when not given; unused rows of deterministic samplers are ignored)"
            );
            say!(
                "schedules: {}",
                Schedule::ALL
                    .iter()
                    .map(|s| s.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            // CleanDiffuser models take their processes' solvers instead.
            say!(
                "CleanDiffuser solvers (--sampler): {}",
                scoreflow::cd::sde::Solver::ALL.map(|s| s.name()).join(", ")
            );
            say!(
                "CleanDiffuser step schedules (--schedule): uniform, quad, cat_cos, quad_cos \
                 for discrete-time processes, their _continuous forms for continuous-time ones"
            );
            Ok(())
        }
    }
}

fn info(path: &Path, memory: bool) -> Result<()> {
    let file = scoreflow::weights::ModelFile::open(path)?;
    // A file that would not load or sample is reported here, not described.
    scoreflow::engine::check_model_file(&file)?;
    let m = &file.meta;
    let params: usize = file
        .tensors
        .iter()
        .filter(|(k, _)| !k.starts_with("normalizer.") && !k.ends_with("attn.mask"))
        // Decision Diffuser: schedule tables and training loss weights are not parameters.
        .filter(|(k, _)| {
            !scoreflow::dd::SCHEDULE_BUFFERS.contains(&k.as_str()) && !k.starts_with("loss_fn.")
        })
        .map(|(_, t)| t.data.len())
        .sum();
    // DD and CleanDiffuser processes carry their own schedules: the
    // k-diffusion sigma fields mean nothing there.
    let arch = m.architecture.as_str();
    let diffusion = if arch == scoreflow::dd::ARCHITECTURE {
        serde_json::json!({"sampler": m.diffusion.sampler, "steps": m.diffusion.steps,
                           "guidance": m.diffusion.guidance})
    } else if scoreflow::cd::ARCHITECTURES.contains(&arch) {
        let mut d = serde_json::json!({"sampler": m.diffusion.sampler,
                                       "schedule": m.diffusion.schedule,
                                       "steps": m.diffusion.steps,
                                       "guidance": m.diffusion.guidance});
        // The legacy DDPM and EDM pipelines take no step schedule (sample
        // refuses --schedule there), so none is shown. The config parses:
        // check_model_file read it above.
        let cfg: Option<scoreflow::cd::CdConfig> = serde_json::from_value(m.config.clone()).ok();
        use scoreflow::cd::SdeClass;
        let class = cfg.map(|c| c.diffusion.class);
        if matches!(class, Some(SdeClass::Ddpm | SdeClass::Edm)) {
            d.as_object_mut().map(|o| o.remove("schedule"));
        } else if let Some(class) = class {
            // The name `--schedule` takes for this process (files written
            // before the families were told apart record "uniform").
            if let Ok(s) = scoreflow::cd::sde::StepSchedule::parse(&m.diffusion.schedule) {
                d["schedule"] = s.name_for(class).into();
            }
        }
        d
    } else {
        serde_json::to_value(&m.diffusion).unwrap_or_default()
    };
    let mut info = serde_json::json!({
        "model": path.display().to_string(),
        "architecture": m.architecture,
        "config": m.config,
        "parameters": params,
        "diffusion": diffusion,
        "normalizer": m.normalizer,
        "source": m.source,
    });
    if scoreflow::cd::ARCHITECTURES.contains(&m.architecture.as_str()) {
        // CleanDiffuser files carry their dataset normalisers as tensors
        // (convert --normalizer), not BESO's scaler kind.
        let (obs, action) = scoreflow::cd::CleanDiffuser::file_normalizers(&file)?;
        let describe = |n: &scoreflow::CdNormalizer| -> serde_json::Value {
            use scoreflow::CdNormalizer as N;
            match n {
                N::Gaussian { mean, .. } => format!("gaussian ({} dims)", mean.len()).into(),
                N::MinMax { min, .. } => format!("min_max ({} dims)", min.len()).into(),
                N::MinMaxUnmasked { min, .. } => {
                    format!("min_max, zero range as 1 ({} dims)", min.len()).into()
                }
                N::Empty => "none".into(),
            }
        };
        info["normalizer"] =
            serde_json::json!({"obs": describe(&obs), "action": describe(&action)});
    }
    f32_digits(&mut info);
    // With --memory every line is one JSON object.
    if memory {
        say!("{info}");
    } else {
        say!("{}", serde_json::to_string_pretty(&info).unwrap());
    }
    if memory {
        let arch = m.architecture.as_str();
        let gpu = Gpu::new()?;
        // Each model type reports its own call buffers.
        let report: Box<dyn Fn(usize) -> Result<serde_json::Value>> =
            if arch == scoreflow::dd::ARCHITECTURE {
                let dd = scoreflow::dd::DecisionDiffuser::from_file(gpu, &file)?;
                Box::new(move |b| dd.memory_report(b))
            } else if scoreflow::cd::ARCHITECTURES.contains(&arch) {
                let cd = scoreflow::cd::CleanDiffuser::from_file(gpu, &file)?;
                Box::new(move |b| cd.memory_report(b))
            } else {
                let model = Model::from_file(gpu, &file)?;
                Box::new(move |b| model.memory_report(b))
            };
        for batch in [1usize, 64, 1024, 4096] {
            // A batch that does not fit is a line of its own, not the end.
            let line = match report(batch) {
                Ok(r) => r,
                Err(e @ scoreflow::Error::TooLarge(_)) => {
                    serde_json::json!({"batch": batch, "error": e.to_string()})
                }
                Err(e) => return Err(e),
            };
            say!("{}", serde_json::to_string(&line).unwrap());
        }
    }
    Ok(())
}

fn sample(model_path: &Path, input: &Path, output: &Path, args: &SamplingArgs) -> Result<()> {
    if is_stdout(output) {
        // Checked before sampling, so a mistaken run costs nothing.
        if std::io::IsTerminal::is_terminal(&std::io::stdout()) {
            return Err(Error::option(
                "--output",
                "`-` writes the safetensors bytes to standard output, which is a terminal \
                 here: redirect it (`> out.safetensors`, a pipe) or name a file",
            ));
        }
    } else {
        refuse_overwrite(output, &[input, model_path])?;
        replaces_only_a_result(output)?;
    }
    let file = scoreflow::weights::ModelFile::open(model_path)?;
    if file.meta.architecture == scoreflow::dd::ARCHITECTURE {
        return sample_dd(&file, input, output, args);
    }
    if scoreflow::cd::ARCHITECTURES.contains(&file.meta.architecture.as_str()) {
        return sample_cd(&file, input, output, args);
    }
    let arch = file.meta.architecture.as_str();
    if !scoreflow::model::ARCHITECTURES.contains(&arch) {
        return Err(scoreflow::engine::unknown_architecture(arch));
    }
    refuse_temperature(args)?;
    // The model file first (as sample_cd).
    let gpu = Gpu::new()?;
    let model = Model::from_file(gpu, &file)?;
    args.apply_submits(model.submits())?;
    let tensors = read_inputs(input)?;
    only_inputs(&tensors, &["obs", "goal", "x_init", "step_noise"], "")?;
    let obs = required(&tensors, input, "obs", "[B, t, S]")?;
    let c = model.dims();
    // The history length, as the engine reads it (a model without
    // observations always spans its whole window).
    let batch = obs.shape[0];
    let t = if c.obs_dim == 0 {
        c.obs_seq_len
    } else {
        obs.shape[1]
    };
    if obs.shape[2] != c.obs_dim {
        return Err(Error::input(
            "obs",
            format!(
                "has shape {:?}: the model's obs_dim is {}",
                obs.shape, c.obs_dim
            ),
        ));
    }
    // A model without goal tokens (G = 0) needs no goal tensor.
    let no_goal = Tensor {
        shape: vec![batch, 0, c.obs_dim],
        data: Vec::new(),
    };
    let goal = match tensors.get("goal") {
        None if c.goal_seq_len == 0 => &no_goal,
        // Upstream's DiffusionGPT without goal conditioning still takes
        // the workspace's [B, G, S] goal and ignores it: so do we, aloud.
        Some(g)
            if c.goal_seq_len == 0
                && g.shape.len() == 3
                && g.shape[0] == batch
                && g.shape[1] > 0
                && g.shape[2] == c.obs_dim =>
        {
            eprintln!(
                "warning: the model has no goal tokens (G = 0: goal conditioning off, or a goal window of 0); \
                 goal {:?} is ignored, as upstream's DiffusionGPT ignores it",
                g.shape
            );
            &no_goal
        }
        _ => input_tensor(&tensors, input, "goal")?,
    };
    expect_shape(
        "goal",
        goal,
        &[batch, c.goal_seq_len, c.obs_dim],
        "[B, G, S]",
    )?;
    if let Some(x) = tensors.get("x_init") {
        expect_shape("x_init", x, &[batch, t, c.action_dim], "[B, t, A]")?;
    }
    let settings = args.settings();
    let resolved = beso_options(&model, args)?;
    let mut step_noise = tensors.get("step_noise").map(|t| t.data.as_slice());
    let info = resolved.sampler.info();
    use scoreflow::diffusion::samplers::Sampler;
    let churns = matches!(info.sampler, Sampler::Euler | Sampler::Heun | Sampler::Dpm2);
    let uses_noise = info.stochastic || (churns && settings.options.s_churn > 0.0);
    if let Some(z) = tensors.get("step_noise") {
        let draws = resolved.steps * info.draws_per_step;
        expect_shape(
            "step_noise",
            z,
            &[draws, batch, t, c.action_dim],
            "[steps x draws, B, t, A]",
        )?;
        // Checked all the same: one layout for every sampler.
        if !uses_noise {
            eprintln!(
                "warning: step_noise is not used by sampler {}{}; ignored (only its shape is \
                 checked, so that one input file serves every sampler)",
                info.name,
                if churns { " without --s-churn" } else { "" }
            );
            step_noise = None;
        }
    }
    let req = SampleRequest {
        obs: &obs.data,
        goal: &goal.data,
        batch,
        x_init: tensors.get("x_init").map(|t| t.data.as_slice()),
        step_noise,
        settings,
    };
    let out = model.sample(&req).map_err(as_flags)?;
    if req.x_init.is_some() && (step_noise.is_some() || !uses_noise) {
        args.warn_unused_seed(if uses_noise {
            "x_init and step_noise"
        } else {
            "x_init (the sampler draws nothing else)"
        });
    }
    let mut result = BTreeMap::new();
    result.insert(
        "x0".to_string(),
        Tensor {
            shape: vec![batch, out.t, c.action_dim],
            data: out.x0,
        },
    );
    result.insert(
        "actions".to_string(),
        Tensor {
            shape: vec![batch, c.action_dim],
            data: out.actions,
        },
    );
    write_outputs(output, &result)
}

/// `sample` for Decision Diffuser models: IN holds `cond_obs` [B, O] and
/// optionally `returns` [B] or [B, 1] (else the model's test_ret), `x_noise`
/// [B, H, O] and `step_noise` [N, B, H, O] (else drawn from the seed); OUT
/// gets `samples` [B, H, O] (the planned trajectory) and `actions` [B, A],
/// both in normalised space.
fn sample_dd(
    file: &scoreflow::weights::ModelFile,
    input: &Path,
    output: &Path,
    args: &SamplingArgs,
) -> Result<()> {
    refuse_options(
        args,
        &[],
        "does not apply to a Decision Diffuser model (a fixed DDPM chain over its \
         own schedule); only --guidance, --seed and --dispatches-per-submit do",
    )?;
    // The model file first (as sample_cd).
    let gpu = Gpu::new()?;
    let dd = scoreflow::dd::DecisionDiffuser::from_file(gpu, file)?;
    args.apply_submits(dd.submits())?;
    let tensors = read_inputs(input)?;
    only_inputs(
        &tensors,
        &["cond_obs", "returns", "x_noise", "step_noise"],
        " of a Decision Diffuser model",
    )?;
    let cond = required(&tensors, input, "cond_obs", "[B, O]")?;
    let batch = cond.shape[0];
    let c = &dd.cfg;
    expect_shape("cond_obs", cond, &[batch, c.obs_dim], "[B, O]")?;
    if let Some(x) = tensors.get("x_noise") {
        expect_shape("x_noise", x, &[batch, c.horizon, c.obs_dim], "[B, H, O]")?;
    }
    if let Some(z) = tensors.get("step_noise") {
        expect_shape(
            "step_noise",
            z,
            &[c.n_timesteps, batch, c.horizon, c.obs_dim],
            "[N, B, H, O]",
        )?;
    }
    let returns = match tensors.get("returns") {
        Some(r) => {
            if r.shape != [batch] && r.shape != [batch, 1] {
                return Err(Error::input(
                    "returns",
                    format!(
                        "has shape {:?}: expected [B] or [B, 1] with B = {batch}",
                        r.shape
                    ),
                ));
            }
            r.data.clone()
        }
        None => vec![dd.cfg.test_ret; batch],
    };
    let out = dd
        .sample(&scoreflow::dd::DdRequest {
            cond_obs: &cond.data,
            returns: &returns,
            batch,
            guidance: args.guidance,
            x_noise: tensors.get("x_noise").map(|t| t.data.as_slice()),
            step_noise: tensors.get("step_noise").map(|t| t.data.as_slice()),
            seed: args.seed.unwrap_or(0),
            return_chain: false,
        })
        .map_err(as_flags)?;
    if tensors.contains_key("x_noise") {
        // (The model refuses x_noise without step_noise.)
        args.warn_unused_seed("x_noise and step_noise");
    }
    let mut result = BTreeMap::new();
    result.insert(
        "samples".to_string(),
        Tensor {
            shape: vec![batch, c.horizon, c.obs_dim],
            data: out.samples,
        },
    );
    result.insert(
        "actions".to_string(),
        Tensor {
            shape: vec![batch, c.action_dim],
            data: out.actions,
        },
    );
    write_outputs(output, &result)
}

/// A CleanDiffuser policy or planner: `condition` [n, cond] (and optionally
/// `prior` [n, ...sample] with `fix_mask` [...sample], `init_noise`
/// [n, ...sample], `step_noise` [draws - 1, n, ...sample], `obs` [n, o] for
/// a planner's inverse dynamics) in, `x0` [n, ...sample] (and `action`
/// [n, a]) out. `--schedule` is its `sample_step_schedule`.
fn sample_cd(
    file: &scoreflow::weights::ModelFile,
    input: &Path,
    output: &Path,
    args: &SamplingArgs,
) -> Result<()> {
    refuse_options(
        args,
        &[
            "--sampler",
            "--steps",
            "--schedule",
            "--extra-steps",
            "--temperature",
            "--warm-start-level",
        ],
        "does not apply to a CleanDiffuser model (a DiffusionSDE over its own \
         alpha/sigma schedule); --sampler, --steps, --schedule (sample_step_schedule), \
         --extra-steps (Diffusion-X), --temperature, --warm-start-level, --guidance and \
         --seed do",
    )?;
    // The model file first: one that is not what its metadata claims is
    // that error, not "input X is not an input of" the claimed family.
    let gpu = Gpu::new()?;
    let cd = scoreflow::cd::CleanDiffuser::from_file(gpu, file)?;
    args.apply_submits(cd.submits())?;
    let tensors = read_inputs(input)?;
    only_inputs(
        &tensors,
        &[
            "condition",
            "prior",
            "fix_mask",
            "init_noise",
            "step_noise",
            "obs",
            "warm_start_reference",
        ],
        " of a CleanDiffuser model",
    )?;
    // [n, cond], or [n, To, obs] frames (ChiUNet1d, PearceMlp): n leads.
    // The model's config decides whether `condition` is needed: a
    // backbone with no condition net takes its n from the noise or prior.
    let empty;
    let cond = match tensors.get("condition") {
        Some(c) => c,
        None if cd.cfg.backbone.cond_dim() == 0 => {
            let n = ["init_noise", "prior"]
                .iter()
                .find_map(|k| tensors.get(*k).and_then(|t| t.shape.first().copied()))
                .ok_or_else(|| {
                    Error::input(
                        "condition",
                        format!(
                            "missing from {}: this model has no condition, so give `init_noise` \
                             or `prior` [n, ...sample] to set n (or `condition` [n, 0])",
                            input.display()
                        ),
                    )
                })?;
            empty = Tensor {
                shape: vec![n, 0],
                data: Vec::new(),
            };
            &empty
        }
        None => input_tensor(&tensors, input, "condition")?,
    };
    if cond.shape.len() < 2 {
        return Err(Error::input(
            "condition",
            format!(
                "has shape {:?}: expected [n, cond] (or [n, To, obs])",
                cond.shape
            ),
        ));
    }
    let solver = args
        .sampler
        .as_deref()
        .map(str::parse::<scoreflow::cd::sde::Solver>)
        .transpose()
        .map_err(as_flags)?;
    // Upstream's legacy DDPM runs all T levels whatever the step count, and
    // its legacy EDM has no step schedule or Diffusion-X.
    let legacy = match cd.cfg.diffusion.class {
        scoreflow::cd::SdeClass::Ddpm => {
            // --steps: T only (the library names any other).
            Some((
                "DDPM",
                &["--sampler", "--steps", "--extra-steps", "--temperature"][..],
            ))
        }
        scoreflow::cd::SdeClass::Edm => {
            Some(("EDM", &["--sampler", "--steps", "--extra-steps"][..]))
        }
        _ => None,
    };
    if let Some((class, used)) = legacy {
        refuse_options(
            args,
            used,
            &format!(
                "does not apply to a legacy {class} model; {} do",
                [used, &["--guidance", "--seed"]].concat().join(", ")
            ),
        )?;
    }
    // After the legacy refusal: those name --schedule as not theirs.
    let step_schedule = args
        .schedule
        .as_deref()
        .map(|name| scoreflow::cd::sde::StepSchedule::parse_for(name, cd.cfg.diffusion.class))
        .transpose()
        .map_err(as_flags)?;
    let n = cond.shape[0];
    let backbone = &cd.cfg.backbone;
    let flat = vec![n, backbone.cond_dim()];
    match backbone.condition_frames() {
        Some((to, obs)) if cond.shape.len() == 3 => {
            expect_shape("condition", cond, &[n, to, obs], "[n, To, obs]")?
        }
        _ => expect_shape("condition", cond, &flat, "[n, cond]")?,
    }
    let sample: Vec<usize> = backbone.sample_shape();
    let per_row: Vec<usize> = std::iter::once(n).chain(sample.iter().copied()).collect();
    for name in ["prior", "init_noise", "warm_start_reference"] {
        if let Some(t) = tensors.get(name) {
            expect_shape(name, t, &per_row, "[n, ...sample]")?;
        }
    }
    // Upstream's sample(warm_start_reference=..., warm_start_forward_level=...):
    // both or neither, and not on the legacy pipelines.
    if let (Some((class, _)), Some(_)) = (legacy, tensors.get("warm_start_reference")) {
        return Err(Error::input(
            "warm_start_reference",
            format!("a legacy {class} model has no warm start; drop this input"),
        ));
    }
    let warm_start = match (tensors.get("warm_start_reference"), args.warm_start_level) {
        (Some(t), Some(level)) => Some(scoreflow::cd::WarmStart {
            reference: &t.data,
            level,
        }),
        (None, None) => None,
        (Some(_), None) => {
            return Err(Error::option(
                "--warm-start-level",
                "missing: the input has a warm_start_reference; give the level (0, 1] it is \
                 noised to",
            ))
        }
        (None, Some(_)) => {
            return Err(Error::input(
                "warm_start_reference",
                format!(
                    "missing from {}: --warm-start-level needs the earlier plan [n, ...sample] \
                     to start from",
                    input.display()
                ),
            ))
        }
    };
    if let Some(t) = tensors.get("fix_mask") {
        expect_shape("fix_mask", t, &sample, "[...sample]")?;
    }
    if let Some(z) = tensors.get("step_noise") {
        expect_step_noise(z, &per_row, "[draws - 1, n, ...sample]")?;
    }
    if let (Some(t), Some(inv)) = (tensors.get("obs"), &cd.cfg.invdyn) {
        expect_shape("obs", t, &[n, inv.o_dim], "[n, o]")?;
    }
    let out = cd
        .sample(&scoreflow::cd::CdRequest {
            condition: &cond.data,
            n,
            solver,
            steps: args.steps,
            step_schedule,
            prior: tensors.get("prior").map(|t| t.data.as_slice()),
            fix_mask: tensors.get("fix_mask").map(|t| t.data.as_slice()),
            obs: tensors.get("obs").map(|t| t.data.as_slice()),
            w_cfg: args.guidance,
            init_noise: tensors.get("init_noise").map(|t| t.data.as_slice()),
            step_noise: tensors.get("step_noise").map(|t| t.data.as_slice()),
            seed: args.seed.unwrap_or(0),
            // Diffusion-X; legacy DDPM's sample_x extra_sample_steps.
            diffusion_x: args.extra_steps.unwrap_or(0),
            temperature: args.temperature,
            warm_start,
        })
        .map_err(as_flags)?;
    if tensors.contains_key("init_noise") {
        // (The model refuses init_noise without the step_noise its solver draws.)
        args.warn_unused_seed("init_noise and any step_noise");
    }
    let mut result = BTreeMap::new();
    result.insert(
        "x0".to_string(),
        Tensor {
            shape: std::iter::once(n)
                .chain(cd.cfg.backbone.sample_shape())
                .collect(),
            data: out.x0,
        },
    );
    if let (Some(action), Some(inv)) = (out.action, &cd.cfg.invdyn) {
        result.insert(
            "action".to_string(),
            Tensor {
                shape: vec![n, inv.a_dim],
                data: action,
            },
        );
    }
    write_outputs(output, &result)
}

/// The tensors of a `sample` input file.
fn read_inputs(input: &Path) -> Result<HashMap<String, Tensor>> {
    let bytes = scoreflow::weights::read_file(input)?;
    Ok(read_safetensors(input, &bytes)?.0)
}

/// Adds a `--profile` result's fields (`device_ms`, `kernel_ms`) to a bench row;
/// null (no timestamp queries on this adapter) says so on stderr.
fn add_profile(row: &mut serde_json::Value, profile: serde_json::Value) {
    match profile {
        serde_json::Value::Object(p) => row
            .as_object_mut()
            .expect("bench rows are objects")
            .extend(p),
        _ => eprintln!("--profile: this adapter has no timestamp queries"),
    }
}

/// Input tensor `name` of the `input` file, or a clear error when it is missing.
fn input_tensor<'a>(
    tensors: &'a HashMap<String, Tensor>,
    input: &Path,
    name: &str,
) -> Result<&'a Tensor> {
    tensors
        .get(name)
        .ok_or_else(|| Error::input(name, format!("missing from {}", input.display())))
}

/// [`input_tensor`] with as many dimensions as `shape` names ("[B, t, S]").
fn required<'a>(
    tensors: &'a HashMap<String, Tensor>,
    input: &Path,
    name: &str,
    shape: &str,
) -> Result<&'a Tensor> {
    let t = input_tensor(tensors, input, name)?;
    if t.shape.len() != shape.split(',').count() {
        return Err(Error::input(
            name,
            format!("has shape {:?}: expected {shape}", t.shape),
        ));
    }
    Ok(t)
}

/// `t` has exactly `shape`; else an error naming both (`names` spells the
/// dimensions, e.g. "[B, t, A]"). Element counts alone would let a
/// transposed tensor through as garbage.
fn expect_shape(name: &str, t: &Tensor, shape: &[usize], names: &str) -> Result<()> {
    if t.shape != shape {
        return Err(Error::input(
            name,
            format!("has shape {:?}: expected {names} = {shape:?}", t.shape),
        ));
    }
    Ok(())
}

/// [`expect_shape`] for a CleanDiffuser `step_noise`: its leading size (the
/// solver's later draws) is checked by the library, so the message shows
/// only the dimensions checked here.
fn expect_step_noise(z: &Tensor, draw: &[usize], names: &str) -> Result<()> {
    if z.shape.len() != draw.len() + 1 || z.shape[1..] != *draw {
        return Err(Error::input(
            "step_noise",
            format!(
                "has shape {:?}: expected {names} = [draws - 1, {}] (draws - 1: the solver's \
                 later draws)",
                z.shape,
                draw.iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    Ok(())
}

/// Whether `a` and `b` are one file: the same path after links, or (Unix)
/// the same inode, which a hard link shares.
fn same_file(a: &Path, b: &Path) -> bool {
    if let (Ok(x), Ok(y)) = (a.canonicalize(), b.canonicalize()) {
        if x == y {
            return true;
        }
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    false
}

/// Refuses an output path that is one of the command's input files: the
/// caller's data is never overwritten.
fn refuse_overwrite(output: &Path, inputs: &[&Path]) -> Result<()> {
    match inputs.iter().find(|i| same_file(output, i)) {
        // The path as given; a link to an input names the input too.
        Some(i) => Err(Error::Overwrite {
            path: output.to_path_buf(),
            why: if output == *i {
                "it is an input of this command".into()
            } else {
                format!(
                    "it is the same file as {}, an input of this command",
                    i.display()
                )
            },
        }),
        None => Ok(()),
    }
}

/// An existing regular file `output` is replaced only if `ours` finds it
/// an earlier output of this kind (reading only its start: a file of any
/// size is judged at once); else the error says it `is_not` one.
/// Character devices and pipes (/dev/null, a FIFO) hold no data to lose; a
/// block device (a disk) does, and is refused like any other data.
fn replaces_only(output: &Path, ours: impl Fn(&Path) -> bool, is_not: &str) -> Result<()> {
    let Ok(meta) = std::fs::metadata(output) else {
        return Ok(());
    };
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = meta.file_type();
        if t.is_char_device() || t.is_fifo() {
            return Ok(());
        }
    }
    let why = if meta.is_dir() {
        "it is a folder; expected a file path".to_string()
    } else if !meta.is_file() {
        "it is a device or other special file, not a regular file".to_string()
    } else if !ours(output) {
        format!("it exists and is not {is_not}")
    } else {
        return Ok(());
    };
    Err(Error::Overwrite {
        path: output.to_path_buf(),
        why,
    })
}

/// The `__metadata__` of a safetensors file, from its header alone.
fn safetensors_metadata(path: &Path) -> Option<serde_json::Map<String, serde_json::Value>> {
    let len = u64::from_le_bytes(
        scoreflow::weights::read_prefix(path, 8)
            .ok()?
            .try_into()
            .ok()?,
    );
    // The safetensors crate's own header cap.
    if len > 100_000_000 {
        return None;
    }
    let bytes = scoreflow::weights::read_prefix(path, 8 + len).ok()?;
    let header: serde_json::Value = serde_json::from_slice(bytes.get(8..)?).ok()?;
    header.get("__metadata__")?.as_object().cloned()
}

/// An existing `output` must be an earlier scoreflow model file (`what`
/// guesses what else it may be): `-o` never replaces other data.
fn replaces_only_a_model(output: &Path, what: &str) -> Result<()> {
    let is_model = |p: &Path| {
        safetensors_metadata(p)
            .and_then(|m| {
                m.get(scoreflow::weights::METADATA_KEY)?
                    .as_str()
                    .map(String::from)
            })
            .is_some_and(|json| {
                serde_json::from_str::<scoreflow::weights::ModelMeta>(&json).is_ok()
            })
    };
    replaces_only(
        output,
        is_model,
        &format!("a scoreflow model file ({what})"),
    )
}

/// BESO's samplers start from sigma_max noise: CleanDiffuser's
/// `--temperature` has no meaning there.
fn refuse_temperature(args: &SamplingArgs) -> Result<()> {
    if args.temperature.is_some() {
        return Err(Error::option(
            "--temperature",
            "applies to CleanDiffuser models only: BESO's samplers start from sigma_max \
             noise (--sigma-max)",
        ));
    }
    if args.warm_start_level.is_some() {
        return Err(Error::option(
            "--warm-start-level",
            "applies to CleanDiffuser models only (upstream's warm_start_forward_level)",
        ));
    }
    Ok(())
}

/// The BESO model's settings for `args`, checked, with a warning for each
/// option given that the sampler or schedule does not take: upstream's
/// samplers ignore those, and so does the engine, but says so (a script may
/// pass one settings set to every sampler).
fn beso_options(model: &Model, args: &SamplingArgs) -> Result<scoreflow::engine::Resolved> {
    refuse_temperature(args)?;
    let resolved = model.resolve(&args.settings()).map_err(as_flags)?;
    let mut used = vec!["--sampler", "--schedule", "--steps", "--extra-steps"];
    used.extend(resolved.sampler.options().iter().map(|&o| flag(o)));
    // sigma_max also scales the drawn start, whatever the schedule.
    used.push("--sigma-max");
    if resolved.schedule.uses("sigma") {
        used.push("--sigma-min");
    }
    if resolved.schedule.uses("rho") {
        used.push("--rho");
    }
    if args.sampler.as_deref() == Some("dpmpp_2m_sde") {
        // The one name upstream BESO spends on another sampler.
        eprintln!(
            "note: --sampler dpmpp_2m_sde is k-diffusion's DPM-Solver++(2M) SDE; upstream \
             BESO's `dpmpp_2m_sde` key runs sample_dpmpp_sde, which is `--sampler dpmpp_sde`"
        );
    }
    for ignored in args.given().into_iter().filter(|f| !used.contains(f)) {
        eprintln!(
            "warning: {ignored} is not used by sampler {} with schedule {}; ignored",
            sampler_name(resolved.sampler),
            resolved.schedule
        );
    }
    Ok(resolved)
}

/// The `__metadata__` key every `sample` output carries.
const OUTPUT_MARK: &str = "scoreflow_output";

/// An existing `--output` must be an earlier `sample` output (marked so in
/// its metadata): never a model, an input set or other data, even one whose
/// tensors have our names.
fn replaces_only_a_result(output: &Path) -> Result<()> {
    replaces_only(
        output,
        |p| safetensors_metadata(p).is_some_and(|meta| meta.contains_key(OUTPUT_MARK)),
        "an earlier sample output (those carry a `scoreflow_output` metadata entry)",
    )
}

/// The CLI flag of a library option name.
/// Numbers that are f32 values widened to f64 (0.10000000149011612) are
/// written with the f32's own shortest digits (0.1).
fn f32_digits(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Number(n) if n.is_f64() => {
            let x = n.as_f64().unwrap_or_default();
            let short = (x as f32).to_string().parse::<f64>().ok();
            if (x as f32) as f64 == x {
                if let Some(n2) = short.and_then(serde_json::Number::from_f64) {
                    *n = n2;
                }
            }
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(f32_digits),
        serde_json::Value::Object(o) => o.values_mut().for_each(f32_digits),
        _ => {}
    }
}

/// `--dispatches-per-submit` (None: one submit per call) on a model's
/// submit control.
fn apply_submits(submits: &scoreflow::gpu::Submits, n: Option<u64>) -> Result<()> {
    let n = n.map(|n| usize::try_from(n).unwrap_or(usize::MAX));
    submits.set_dispatches_per_submit(n).map_err(as_flags)
}

fn flag(option: &str) -> &'static str {
    match option {
        "sampler" | "solver" => "--sampler",
        "schedule" => "--schedule",
        "steps" => "--steps",
        "sigma_min" => "--sigma-min",
        "sigma_max" => "--sigma-max",
        "rho" => "--rho",
        "guidance" | "w_cfg" => "--guidance",
        "s_churn" => "--s-churn",
        "s_tmin" => "--s-tmin",
        "s_tmax" => "--s-tmax",
        "s_noise" => "--s-noise",
        "eta" => "--eta",
        "extra_steps" | "diffusion_x" => "--extra-steps",
        "warm_start_forward_level" | "warm_start" => "--warm-start-level",
        "dispatches_per_submit" => "--dispatches-per-submit",
        "temperature" => "--temperature",
        _ => "",
    }
}

/// [`as_flags`] for `bench`, which has only these three of the flags.
fn as_bench_flags(e: Error) -> Error {
    match e {
        Error::BadOption { ref name, .. }
            if ["--sampler", "--steps", "--guidance"].contains(&flag(name)) =>
        {
            as_flags(e)
        }
        e => e,
    }
}

/// A library error with its option named by the CLI flag that sets it.
fn as_flags(e: Error) -> Error {
    match e {
        // Named by the flag that gave it, like every other bad option.
        Error::UnknownSampler { found, expected } => Error::BadOption {
            name: "--sampler".into(),
            reason: format!("unknown sampler {found:?}: expected one of {expected}"),
        },
        Error::UnknownSchedule { found, expected } => Error::BadOption {
            name: "--schedule".into(),
            reason: format!("unknown schedule {found:?}: expected one of {expected}"),
        },
        Error::BadOption { name, reason } if !flag(&name).is_empty() => Error::BadOption {
            name: flag(&name).to_string(),
            reason,
        },
        e => e,
    }
}

fn sampler_name(s: scoreflow::diffusion::samplers::Sampler) -> &'static str {
    SAMPLERS
        .iter()
        .find(|i| i.sampler == s)
        .map_or("?", |i| i.name)
}

/// Refuses any input tensor not in `allowed` (`of` names the model kind).
fn only_inputs(tensors: &HashMap<String, Tensor>, allowed: &[&str], of: &str) -> Result<()> {
    match tensors.keys().find(|k| !allowed.contains(&k.as_str())) {
        Some(k) => Err(Error::input(
            k,
            format!("is not an input{of}: expected {}", allowed.join(", ")),
        )),
        None => Ok(()),
    }
}

/// Refuses any sampling option given on the command line that is not in
/// `used` (flags, e.g. "--steps"), with `why`: an option the model would
/// ignore must not look as if it had been applied.
fn refuse_options(args: &SamplingArgs, used: &[&str], why: &str) -> Result<()> {
    match args.given().into_iter().find(|flag| !used.contains(flag)) {
        Some(flag) => Err(Error::option(flag, why)),
        None => Ok(()),
    }
}

fn write_outputs(output: &Path, result: &BTreeMap<String, Tensor>) -> Result<()> {
    // The marker that lets a later run replace this file (and no other).
    let meta = HashMap::from([(OUTPUT_MARK.to_string(), "sample".to_string())]);
    let bytes = safetensors_bytes(result, Some(meta))?;
    if is_stdout(output) {
        use std::io::Write as _;
        let mut out = std::io::stdout().lock();
        return (out.write_all(&bytes).and_then(|()| out.flush())).map_err(|source| Error::Write {
            path: PathBuf::from("stdout"),
            source,
        });
    }
    std::fs::write(output, bytes).map_err(|source| Error::Write {
        path: output.to_path_buf(),
        source,
    })
}

/// `-`: `sample --output -` writes to standard output.
fn is_stdout(p: &Path) -> bool {
    p.as_os_str() == "-"
}

/// Refuses `-` where a command writes a file and reports it on stdout:
/// rather than a file named `-` appearing.
fn refuse_stdout(p: &Path, flag: &str) -> Result<()> {
    if is_stdout(p) {
        return Err(Error::option(
            flag,
            "`-` (standard output) is taken by `sample --output` only; this command writes a \
             file: name one",
        ));
    }
    Ok(())
}

/// `--batch`/`--guidance`'s comma-separated values, each named once (bench
/// would time a repeat twice, and scripts keyed by setting would keep one
/// of the two lines).
fn parse_list<T: std::str::FromStr + PartialEq + std::fmt::Display>(
    name: &str,
    s: &str,
) -> Result<Vec<T>> {
    let values: Vec<T> = (s.split(','))
        .map(|v| {
            v.trim().parse().map_err(|_| {
                Error::option(
                    name,
                    format!("{v:?} in {s:?}: expected a comma-separated list of numbers"),
                )
            })
        })
        .collect::<Result<_>>()?;
    for (i, v) in values.iter().enumerate() {
        if values[..i].contains(v) {
            return Err(Error::option(
                name,
                format!("{s:?} lists {v} twice: expected each value once"),
            ));
        }
    }
    Ok(values)
}

/// Whether `bytes` is an SVG picture: its first element, after an optional
/// BOM, XML declaration, comments and doctype, is `<svg` (any XML file
/// would pass a look at its first line).
fn is_svg(bytes: &[u8]) -> bool {
    let text = String::from_utf8_lossy(&bytes[..bytes.len().min(4096)]);
    let mut rest = text.trim_start_matches('\u{feff}').trim_start();
    loop {
        let end = if rest.starts_with("<?") {
            rest.find("?>").map(|i| i + 2)
        } else if rest.starts_with("<!--") {
            rest.find("-->").map(|i| i + 3)
        } else if rest.starts_with("<!") {
            // A doctype's internal subset [...] holds '>'s of its own.
            let open = rest
                .find('[')
                .filter(|&i| rest.find('>').is_none_or(|j| i < j));
            match open {
                Some(i) => rest[i..].find("]>").map(|j| i + j + 2),
                None => rest.find('>').map(|i| i + 1),
            }
        } else {
            return rest.starts_with("<svg");
        };
        match end {
            Some(i) => rest = rest[i..].trim_start(),
            None => return false,
        }
    }
}

fn demo(
    model: &Path,
    episodes: usize,
    json: bool,
    svg: Option<&Path>,
    sampling: &SamplingArgs,
) -> Result<()> {
    let most = scoreflow::policy::MAX_ENVS;
    if episodes == 0 || episodes > most {
        return Err(Error::option(
            "--episodes",
            format!("{episodes}: expected 1 to {most} episodes (one batch row each)"),
        ));
    }
    // The default (a path inside the checkout) also works from elsewhere.
    let bundled = Path::new(env!("CARGO_MANIFEST_DIR")).join(model);
    let model = if model.is_relative() && !model.exists() && bundled.is_file() {
        bundled.as_path()
    } else {
        model
    };
    // The default goes to the checkout's docs/ (the README's picture) when
    // run there, else to demo.svg here: no folder is made.
    let svg = svg.unwrap_or(if Path::new("docs").is_dir() {
        Path::new("docs/demo.svg")
    } else {
        Path::new("demo.svg")
    });
    refuse_stdout(svg, "--svg")?;
    refuse_overwrite(svg, &[model])?;
    // The folder must exist, as for every other output (checked before the
    // run, not after it).
    if let Some(dir) = svg.parent().filter(|d| !d.as_os_str().is_empty()) {
        if !dir.is_dir() {
            return Err(Error::option(
                "--svg",
                format!(
                    "{}: its folder {} does not exist",
                    svg.display(),
                    dir.display()
                ),
            ));
        }
    }
    // An existing file is replaced only if it is a picture (an earlier demo's).
    replaces_only(
        svg,
        |p| scoreflow::weights::read_prefix(p, 4096).is_ok_and(|b| is_svg(&b)),
        "an SVG picture",
    )?;
    let gpu = Gpu::new()?;
    let adapter = gpu.adapter.to_string();
    let m = std::sync::Arc::new(Model::open(gpu, model)?);
    sampling.apply_submits(m.submits())?;
    let resolved = beso_options(&m, sampling)?;
    let settings = sampling.settings();
    let progress = !json && std::io::IsTerminal::is_terminal(&std::io::stderr());
    let report = scoreflow::demo::run(m, episodes, settings.clone(), progress)?;
    std::fs::write(svg, scoreflow::demo::svg(&report)).map_err(|source| Error::Write {
        path: svg.to_path_buf(),
        source,
    })?;
    let mut j = report.json(&adapter, &settings);
    // The settings the policy ran with, the model's defaults filled in.
    j["sampler"] = sampler_name(resolved.sampler).into();
    j["schedule"] = resolved.schedule.to_string().into();
    j["steps"] = resolved.steps.into();
    // The f32's shortest decimal (1.2, not 1.2000000476837158).
    j["guidance"] = (resolved.guidance.to_string().parse::<f64>())
        .unwrap_or(1.0)
        .into();
    if json {
        say!("{j}");
        return Ok(());
    }
    let pct = |k: &str| 100.0 * j["mode_fractions"][k].as_f64().unwrap_or(0.0);
    say!("adapter          {adapter}");
    say!("episodes         {}", report.episodes);
    say!("success rate     {:.1}%", 100.0 * report.success_rate());
    say!(
        "obstacle passed  left {:.1}%, right {:.1}% (never crossed {:.1}%)",
        pct("left"),
        pct("right"),
        pct("none")
    );
    say!(
        "time per action  {:.3} ms ({} environments per call, {:.1} ms per call)",
        1e3 * report.seconds / report.actions.max(1) as f64,
        report.episodes,
        1e3 * report.seconds / report.policy_calls.max(1) as f64
    );
    say!(
        "first {} calls    {:.1} s (not timed above: each new history length builds its \
         buffers, and a cold shader cache compiles the kernels)",
        report.warmup_calls,
        report.warmup_seconds
    );
    say!("picture          {}", svg.display());
    Ok(())
}
