//! Schedules against upstream's fixtures, and their invariants and errors.

use std::path::{Path, PathBuf};

use scoreflow::diffusion::schedule::{linspace, sigmas, Schedule, MAX_STEPS};

/// The case folders of one upstream's fixtures; CI keeps `shared/` beside the checkout.
fn fixture_cases(upstream: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/fixtures")
        .join(upstream)
        .join("cases");
    let entries = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("fixture cases expected at {}: {e}", dir.display()));
    let mut cases: Vec<PathBuf> = entries.map(|e| e.unwrap().path()).collect();
    assert!(!cases.is_empty(), "no fixture cases in {}", dir.display());
    cases.sort();
    cases
}

fn read_json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

fn read_f32(path: &Path, name: &str) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    let file = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let view = file.tensor(name).unwrap();
    assert_eq!(
        view.dtype(),
        safetensors::Dtype::F32,
        "{}: {name}",
        path.display()
    );
    view.data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

/// Distance in units in the last place between two finite f32 of the same sign.
fn ulps(a: f32, b: f32) -> u32 {
    (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs() as u32
}

#[test]
fn fixture_sigmas_are_bit_exact() {
    for case in fixture_cases("beso") {
        let json = read_json(&case.join("case.json"));
        let schedule: Schedule = json["schedule"].as_str().unwrap().parse().unwrap();
        let steps = json["steps"].as_u64().unwrap() as usize;
        let bound = |key: &str| json[key].as_f64().unwrap() as f32;
        // The fixtures' karras schedules use k-diffusion's rho 7 (fixture README).
        let got = sigmas(schedule, steps, bound("sigma_min"), bound("sigma_max"), 7.0).unwrap();

        let want = read_f32(&case.join("expected.safetensors"), "sigmas");

        let name = case.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(got.len(), want.len(), "{name}: length");
        let worst = got
            .iter()
            .zip(&want)
            .map(|(&g, &w)| ulps(g, w))
            .max()
            .unwrap();
        println!("{name}: {schedule} n={steps}: max {worst} ulp");
        assert_eq!(got, want, "{name}: {schedule} n={steps}, max {worst} ulp");
    }
}

/// torch.linspace in f32 against real torch output: the CleanDiffuser fixtures' `schedule_t`
/// for the `uniform_continuous` step schedule is `torch.linspace(t0, t1, N + 1)`. Their
/// non-zero start makes these the cases that tell fused from unfused multiply-adds.
#[test]
fn linspace_matches_torch_fixtures() {
    let mut checked = 0;
    for case in fixture_cases("cleandiffuser") {
        let json = read_json(&case.join("case.json"));
        if json["call"]["sample_step_schedule"] != "uniform_continuous" {
            continue;
        }
        let steps = json["call"]["sample_steps"].as_u64().unwrap() as usize;
        let want = read_f32(&case.join("expected.safetensors"), "schedule_t");
        let got = linspace(want[0], want[steps], steps + 1);
        assert_eq!(got, want, "{}", case.display());
        checked += 1;
    }
    assert!(checked > 0, "no uniform_continuous cases");
}

#[test]
fn every_schedule_is_finite_decreasing_and_ends_in_zero() {
    // rho matters only for karras (BESO's 5, k-diffusion's 7) and polyexponential (default 1).
    let runs = Schedule::ALL
        .into_iter()
        .map(|s| (s, 7.0))
        .chain([(Schedule::Karras, 5.0), (Schedule::PolyExponential, 1.0)]);
    for (schedule, rho) in runs {
        for n in [1, 2, 3, 10, 100] {
            if n < schedule.min_steps() {
                continue;
            }
            let s = sigmas(schedule, n, 0.005, 1.0, rho).unwrap();
            let label = format!("{schedule} rho={rho} n={n}: {s:?}");
            assert_eq!(s.len(), n + 1, "{label}");
            assert_eq!(*s.last().unwrap(), 0.0, "{label}");
            assert!(s.iter().all(|v| v.is_finite()), "{label}");
            assert!(s[..n].iter().all(|&v| v > 0.0), "{label}");
            // iDDPM picks from a finite table and repeats sigmas when n is large;
            // polyexponential with rho > 1 flattens onto sigma_min in f32.
            let strictly = !(schedule == Schedule::Iddpm
                || schedule == Schedule::PolyExponential && rho > 1.0);
            assert!(
                s.windows(2)
                    .all(|w| if strictly { w[0] > w[1] } else { w[0] >= w[1] }),
                "{label}"
            );
        }
    }
}

#[test]
fn schedules_honour_their_bounds() {
    let (smin, smax) = (0.005_f32, 1.0_f32);
    for schedule in [
        Schedule::Exponential,
        Schedule::Karras,
        Schedule::Linear,
        Schedule::PolyExponential,
    ] {
        for n in [2, 3, 10, 100] {
            let s = sigmas(schedule, n, smin, smax, 7.0).unwrap();
            let rel = |a: f32, b: f32| ((a - b) / b).abs();
            assert!(rel(s[0], smax) < 1e-6, "{schedule} n={n}: first {}", s[0]);
            assert!(
                rel(s[n - 1], smin) < 1e-5,
                "{schedule} n={n}: last {}",
                s[n - 1]
            );
        }
    }
    let iddpm = sigmas(Schedule::Iddpm, 10, smin, smax, 7.0).unwrap();
    assert!(
        iddpm[..10].iter().all(|&v| (smin..=smax).contains(&v)),
        "{iddpm:?}"
    );
    // Upstream's VE bug: the last sigma overshoots below sigma_min.
    let ve = sigmas(Schedule::Ve, 10, smin, smax, 7.0).unwrap();
    assert_eq!(ve[0], smax);
    assert!(ve[9] < smin, "{ve:?}");
    assert!(sigmas(Schedule::CosineBeta, 10, smin, smax, 7.0).unwrap()[0] == 0.999);
}

#[test]
fn bad_options_are_errors_naming_the_option() {
    let err = |schedule, n, smin, smax, rho| {
        sigmas(schedule, n, smin, smax, rho)
            .unwrap_err()
            .to_string()
    };
    let cases = [
        (
            err(Schedule::Karras, 0, 0.005, 1.0, 7.0),
            "`steps`",
            "between 1 and",
        ),
        (
            err(Schedule::Linear, MAX_STEPS + 1, 0.005, 1.0, 7.0),
            "`steps`",
            "between 1 and",
        ),
        (
            err(Schedule::Exponential, 3, 1.0, 1.0, 7.0),
            "`sigma_min`",
            "below sigma_max",
        ),
        (
            err(Schedule::Exponential, 3, 2.0, 1.0, 7.0),
            "`sigma_min`",
            "below sigma_max",
        ),
        (
            err(Schedule::Linear, 3, f32::NAN, 1.0, 7.0),
            "`sigma_min`",
            "finite and positive",
        ),
        (
            err(Schedule::Linear, 3, 0.005, f32::INFINITY, 7.0),
            "`sigma_max`",
            "finite",
        ),
        (
            err(Schedule::Vp, 3, 0.0, 1.0, 7.0),
            "`sigma_min`",
            "positive",
        ),
        (
            err(Schedule::Karras, 3, 0.005, 1.0, 0.0),
            "`rho`",
            "positive",
        ),
        (
            err(Schedule::Iddpm, 3, 1e-9, 1e-8, 7.0),
            "`sigma_min`",
            "no iDDPM sigma",
        ),
    ];
    for (message, option, expectation) in cases {
        assert!(
            message.contains(option) && message.contains(expectation),
            "{message}"
        );
    }
    let unknown = "cosine".parse::<Schedule>().unwrap_err().to_string();
    for name in Schedule::ALL.map(Schedule::name) {
        assert!(unknown.contains(name), "{unknown}");
    }
    assert!(unknown.contains("\"cosine\""), "{unknown}");
}

/// Upstream's `get_sigmas_ve(1, ..)` is `[nan, 0]` and `get_iddpm_sigmas(1, ..)` raises
/// ZeroDivisionError (both divide by n - 1): one step is an error naming the schedule and
/// its minimum, from the library itself.
#[test]
fn ve_and_iddpm_need_two_steps() {
    for schedule in [Schedule::Ve, Schedule::Iddpm] {
        assert_eq!(schedule.min_steps(), 2);
        let e = sigmas(schedule, 1, 0.005, 1.0, 7.0).unwrap_err();
        let m = e.to_string();
        assert!(
            matches!(&e, scoreflow::Error::BadOption { name, .. } if name == "steps"),
            "{m}"
        );
        assert!(
            m.contains(&format!("the {schedule} schedule needs at least 2 steps"))
                && m.contains("got 1"),
            "{m}"
        );
        // Two steps are defined upstream: t / (n - 1) and (len - 1) / (n - 1).
        let s = sigmas(schedule, 2, 0.005, 1.0, 7.0).unwrap();
        assert_eq!(s.len(), 3, "{schedule}: {s:?}");
        assert!(
            s[..2].iter().all(|&v| v > 0.0 && v.is_finite()),
            "{schedule}: {s:?}"
        );
    }
}

/// Every other schedule is defined at one step upstream: `torch.linspace(a, b, 1)` is `[a]`,
/// so the one sigma is the first of any longer schedule, bit for bit (sigma_max for
/// exponential, karras, linear and polyexponential; vp at t = 1); cosine_beta's
/// `np.linspace(0, 2, 2)` gives the clipped beta 0.999.
#[test]
fn one_step_schedules_are_upstreams() {
    for (smin, smax, rho) in [(0.005, 1.0, 7.0), (0.05, 80.0, 5.0), (0.002, 3.5, 1.0)] {
        for schedule in Schedule::ALL {
            if schedule.min_steps() > 1 {
                continue;
            }
            let one = sigmas(schedule, 1, smin, smax, rho).unwrap();
            let label = format!("{schedule} {smin} {smax} {rho}: {one:?}");
            assert_eq!(one.len(), 2, "{label}");
            assert_eq!(one[1], 0.0, "{label}");
            if schedule == Schedule::CosineBeta {
                assert_eq!(one[0], 0.999, "{label}");
            } else {
                let two = sigmas(schedule, 2, smin, smax, rho).unwrap();
                assert_eq!(one[0], two[0], "{label} vs {two:?}");
            }
        }
        let exact = |schedule| sigmas(schedule, 1, smin, smax, rho).unwrap()[0];
        assert_eq!(exact(Schedule::Linear), smax);
        assert!((exact(Schedule::Exponential) / smax - 1.0).abs() < 1e-6);
        assert!((exact(Schedule::Karras) / smax - 1.0).abs() < 1e-5);
        assert!((exact(Schedule::PolyExponential) / smax - 1.0).abs() < 1e-5);
        // sqrt(exp(19.9 / 2 + 0.1) - 1), whatever the bounds.
        let vp = ((19.9f64 / 2.0 + 0.1).exp() - 1.0).sqrt() as f32;
        assert!((exact(Schedule::Vp) / vp - 1.0).abs() < 1e-6);
    }
}
