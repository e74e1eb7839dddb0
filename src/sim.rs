//! The demo task: a point mass in the plane that must reach a goal past a disc.
//!
//! Rust twin of `weights/demo/task.py`. Both compute in `f32` with the same
//! operations in the same order, so a fixed action sequence gives the same
//! observations in both languages (the unit tests replay
//! `tests/fixtures/demo/sim_trace.safetensors`, written by the Python task).
//!
//! Layout (world units):
//! - start `(0, -1)` plus a caller-chosen jitter (uniform in
//!   `±START_JITTER` per axis when drawn by the Python scripts);
//! - goals `(-0.45, 1)`, `(-0.15, 1)`, `(0.15, 1)`, `(0.45, 1)` (index 0..=3);
//!   none at `x = 0`: BESO's goal dropout zeroes goal features in scaled
//!   space, where 0 is the data mean (x ≈ 0 by symmetry), so a goal there
//!   would be confused with every goal whose `gx` was dropped in training;
//! - obstacle: a disc of radius 0.35 at the origin, right between start and
//!   goals, so a trajectory passes it on the left or on the right.
//!
//! Observation `S = 4`: `[px, py, vx, vy]`. Action `A = 2`: an acceleration
//! command. One step (`dt = 0.1`), in this order:
//!
//! ```text
//! a  = clamp(action, -1, 1)            per axis
//! v  = v * 0.8 + a * 0.25              DAMPING = 0.8, ACCEL_GAIN = 2.5 * dt = 0.25
//! p  = p + v * 0.1                     DT = 0.1
//! steps += 1
//! collided |= |p - c|² < r²            (x*x + y*y; r² = 0.35f32 * 0.35f32)
//! mode: at the first step whose new py >= 0 while the previous py < 0,
//!       Left if the new px < 0, else Right (None until then)
//! success |= !collided && |p - g|² <= tol²   (tol = 0.1)
//! done = collided || success || steps >= MAX_STEPS (60)
//! ```
//!
//! The flags are sticky; stepping after `done` keeps integrating. With
//! `a = 1` held the speed tends to `0.25 / 0.2 = 1.25` units per second.
//! The goal handed to a policy is the goal *state* `[gx, gy, 0, 0]` (BESO's
//! goals share the state embedding, so they have `S` dimensions).

use crate::error::{Error, Result};
use glam::Vec2;
use std::fmt::Write as _;

/// Seconds per step.
pub const DT: f32 = 0.1;
/// Velocity kept per step.
pub const DAMPING: f32 = 0.8;
/// Velocity added per unit of action per step (`2.5 * DT`).
pub const ACCEL_GAIN: f32 = 0.25;
/// Actions are clamped to `[-ACTION_LIMIT, ACTION_LIMIT]` per axis.
pub const ACTION_LIMIT: f32 = 1.0;
/// Observation dimension `[px, py, vx, vy]`.
pub const OBS_DIM: usize = 4;
/// Action dimension `[ax, ay]`.
pub const ACTION_DIM: usize = 2;
/// Nominal start position (before jitter).
pub const START: Vec2 = Vec2::new(0.0, -1.0);
/// Half-width of the start jitter the demo scripts draw per axis.
pub const START_JITTER: f32 = 0.05;
/// Goal positions, by goal index.
pub const GOALS: [Vec2; 4] = [
    Vec2::new(-0.45, 1.0),
    Vec2::new(-0.15, 1.0),
    Vec2::new(0.15, 1.0),
    Vec2::new(0.45, 1.0),
];
/// Centre of the disc obstacle.
pub const OBSTACLE_CENTER: Vec2 = Vec2::ZERO;
/// Radius of the disc obstacle.
pub const OBSTACLE_RADIUS: f32 = 0.35;
/// Success when within this distance of the goal.
pub const GOAL_TOLERANCE: f32 = 0.1;
/// Episode length limit.
pub const MAX_STEPS: usize = 60;

/// Which side of the obstacle an episode passed: the sign of `px` at the
/// first crossing of `y = 0`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Mode {
    /// Has not crossed `y = 0` (yet).
    None,
    /// Crossed with `px < 0`.
    Left,
    /// Crossed with `px >= 0`.
    Right,
}

impl Mode {
    /// The code the fixtures use: none 0, left -1, right +1.
    pub fn code(self) -> f32 {
        match self {
            Mode::None => 0.0,
            Mode::Left => -1.0,
            Mode::Right => 1.0,
        }
    }

    /// `"none"`, `"left"` or `"right"` (as in the Python task).
    pub fn name(self) -> &'static str {
        match self {
            Mode::None => "none",
            Mode::Left => "left",
            Mode::Right => "right",
        }
    }
}

/// What one [`PointMass::step`] returns.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// `[px, py, vx, vy]` after the step.
    pub obs: [f32; OBS_DIM],
    /// The mass has entered the obstacle (sticky).
    pub collided: bool,
    /// The mass has reached the goal without colliding (sticky).
    pub success: bool,
    /// `collided || success || steps >= MAX_STEPS`.
    pub done: bool,
}

/// The fixed layout of the task, for drawing and for callers that want it
/// as values rather than constants.
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    pub start: Vec2,
    pub goals: Vec<Vec2>,
    pub obstacle_center: Vec2,
    pub obstacle_radius: f32,
    pub goal_tolerance: f32,
    pub max_steps: usize,
}

impl Default for Task {
    fn default() -> Self {
        Task {
            start: START,
            goals: GOALS.to_vec(),
            obstacle_center: OBSTACLE_CENTER,
            obstacle_radius: OBSTACLE_RADIUS,
            goal_tolerance: GOAL_TOLERANCE,
            max_steps: MAX_STEPS,
        }
    }
}

/// The goal state `[gx, gy, 0, 0]` given to the policy for a goal index.
pub fn goal_state(goal_index: usize) -> Result<[f32; OBS_DIM]> {
    let g = goal_position(goal_index)?;
    Ok([g.x, g.y, 0.0, 0.0])
}

fn goal_position(goal_index: usize) -> Result<Vec2> {
    GOALS
        .get(goal_index)
        .copied()
        .ok_or_else(|| Error::BadInput {
            name: "goal_index".into(),
            reason: format!(
                "{goal_index} is out of range; the task has goals 0..={}",
                GOALS.len() - 1
            ),
        })
}

/// The environment: position, velocity, step count and the sticky flags.
#[derive(Clone, Debug, PartialEq)]
pub struct PointMass {
    pub pos: Vec2,
    pub vel: Vec2,
    pub goal_index: usize,
    pub goal: Vec2,
    pub steps: usize,
    pub collided: bool,
    pub success: bool,
    pub mode: Mode,
}

impl PointMass {
    /// A fresh episode at `START + jitter`, at rest, heading for `GOALS[goal_index]`.
    /// The caller draws the jitter (there is no RNG in here).
    pub fn new(goal_index: usize, jitter: Vec2) -> Result<Self> {
        let goal = goal_position(goal_index)?;
        Ok(PointMass {
            pos: START + jitter,
            vel: Vec2::ZERO,
            goal_index,
            goal,
            steps: 0,
            collided: false,
            success: false,
            mode: Mode::None,
        })
    }

    /// Restarts in place; returns the first observation.
    pub fn reset(&mut self, goal_index: usize, jitter: Vec2) -> Result<[f32; OBS_DIM]> {
        *self = PointMass::new(goal_index, jitter)?;
        Ok(self.obs())
    }

    /// `[px, py, vx, vy]`.
    pub fn obs(&self) -> [f32; OBS_DIM] {
        [self.pos.x, self.pos.y, self.vel.x, self.vel.y]
    }

    /// The goal state `[gx, gy, 0, 0]` for the policy.
    pub fn goal_state(&self) -> [f32; OBS_DIM] {
        [self.goal.x, self.goal.y, 0.0, 0.0]
    }

    /// `collided || success || steps >= MAX_STEPS`.
    pub fn done(&self) -> bool {
        self.collided || self.success || self.steps >= MAX_STEPS
    }

    /// Advances one step with the action clamped to `[-1, 1]` per axis.
    pub fn step(&mut self, action: [f32; ACTION_DIM]) -> StepResult {
        let a =
            Vec2::from_array(action).clamp(Vec2::splat(-ACTION_LIMIT), Vec2::splat(ACTION_LIMIT));
        self.vel = self.vel * DAMPING + a * ACCEL_GAIN;
        let prev_y = self.pos.y;
        self.pos += self.vel * DT;
        self.steps += 1;
        if (self.pos - OBSTACLE_CENTER).length_squared() < OBSTACLE_RADIUS * OBSTACLE_RADIUS {
            self.collided = true;
        }
        if self.mode == Mode::None && prev_y < 0.0 && self.pos.y >= 0.0 {
            self.mode = if self.pos.x < 0.0 {
                Mode::Left
            } else {
                Mode::Right
            };
        }
        if !self.collided
            && (self.pos - self.goal).length_squared() <= GOAL_TOLERANCE * GOAL_TOLERANCE
        {
            self.success = true;
        }
        StepResult {
            obs: self.obs(),
            collided: self.collided,
            success: self.success,
            done: self.done(),
        }
    }
}

/// One trajectory for [`trajectories_svg`]: its positions, whether it
/// succeeded, and its mode.
pub type Trajectory = (Vec<Vec2>, bool, Mode);

/// Draws trajectories over the task layout as a standalone SVG document.
///
/// Left-mode paths are blue, right-mode orange, paths that never crossed
/// grey; failed episodes are dashed. Goals are drawn with their tolerance
/// circle, the obstacle as a filled disc, the start as a small square.
pub fn trajectories_svg(trajs: &[Trajectory], goals: &[Vec2], obstacle: (Vec2, f32)) -> String {
    const SCALE: f32 = 200.0;
    const MIN: Vec2 = Vec2::new(-1.25, -1.25);
    const MAX: Vec2 = Vec2::new(1.25, 1.3);
    let (w, h) = ((MAX.x - MIN.x) * SCALE, (MAX.y - MIN.y) * SCALE);
    // World y points up, SVG y down.
    let px = |p: Vec2| Vec2::new((p.x - MIN.x) * SCALE, (MAX.y - p.y) * SCALE);
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w:.0}" height="{h:.0}" viewBox="0 0 {w:.0} {h:.0}">"#
    );
    let _ = writeln!(s, r##"<rect width="100%" height="100%" fill="#ffffff"/>"##);
    let (c, r) = (px(obstacle.0), obstacle.1 * SCALE);
    let _ = writeln!(
        s,
        r##"<circle cx="{:.1}" cy="{:.1}" r="{r:.1}" fill="#9a9a9a" stroke="#555555" stroke-width="2"/>"##,
        c.x, c.y
    );
    for g in goals {
        let q = px(*g);
        let _ = writeln!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="{:.1}" fill="#2ca02c" fill-opacity="0.15" stroke="#2ca02c" stroke-width="1.5"/>"##,
            q.x,
            q.y,
            GOAL_TOLERANCE * SCALE
        );
        let _ = writeln!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="3" fill="#2ca02c"/>"##,
            q.x, q.y
        );
    }
    let st = px(START);
    let _ = writeln!(
        s,
        r##"<rect x="{:.1}" y="{:.1}" width="10" height="10" fill="#333333"/>"##,
        st.x - 5.0,
        st.y - 5.0
    );
    for (path, success, mode) in trajs {
        if path.is_empty() {
            continue;
        }
        let colour = match mode {
            Mode::Left => "#1f77b4",
            Mode::Right => "#ff7f0e",
            Mode::None => "#7f7f7f",
        };
        let dash = if *success {
            ""
        } else {
            r#" stroke-dasharray="6 4""#
        };
        let mut points = String::new();
        for p in path {
            let q = px(*p);
            let _ = write!(points, "{:.1},{:.1} ", q.x, q.y);
        }
        let _ = writeln!(
            s,
            r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-opacity="0.6" stroke-width="1.5"{dash}/>"#,
            points.trim_end()
        );
    }
    let left = trajs.iter().filter(|t| t.2 == Mode::Left).count();
    let right = trajs.iter().filter(|t| t.2 == Mode::Right).count();
    let ok = trajs.iter().filter(|t| t.1).count();
    let _ = writeln!(
        s,
        r##"<text x="10" y="22" font-family="sans-serif" font-size="16" fill="#333333">{} episodes, {ok} reached the goal: <tspan fill="#1f77b4">{left} left</tspan>, <tspan fill="#ff7f0e">{right} right</tspan></text>"##,
        trajs.len()
    );
    s.push_str("</svg>\n");
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::{read_safetensors, Tensor};
    use std::collections::HashMap;
    use std::path::PathBuf;

    fn fixture(name: &str) -> HashMap<String, Tensor> {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/demo")
            .join(name);
        let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        read_safetensors(&path, &bytes).expect("fixture parses").0
    }

    fn get<'a>(t: &'a HashMap<String, Tensor>, name: &str) -> &'a Tensor {
        t.get(name)
            .unwrap_or_else(|| panic!("fixture lacks `{name}`"))
    }

    #[test]
    fn constants_match_the_python_task() {
        let t = fixture("sim_trace.safetensors");
        let c = &get(&t, "constants").data;
        let ours = [
            DT,
            DAMPING,
            ACCEL_GAIN,
            ACTION_LIMIT,
            OBSTACLE_RADIUS,
            GOAL_TOLERANCE,
            MAX_STEPS as f32,
            START_JITTER,
        ];
        assert_eq!(c.as_slice(), ours.as_slice());
        assert_eq!(get(&t, "start").data, START.to_array().to_vec());
        assert_eq!(
            get(&t, "obstacle_center").data,
            OBSTACLE_CENTER.to_array().to_vec()
        );
        let goals: Vec<f32> = GOALS.iter().flat_map(|g| g.to_array()).collect();
        assert_eq!(get(&t, "goals").data, goals);
    }

    #[test]
    fn replays_the_python_trace() {
        let t = fixture("sim_trace.safetensors");
        let actions = get(&t, "actions");
        let (episodes, steps) = (actions.shape[0], actions.shape[1]);
        assert_eq!(actions.shape, vec![episodes, steps, ACTION_DIM]);
        let obs = &get(&t, "obs").data;
        let (jitter, goal_index) = (&get(&t, "jitter").data, &get(&t, "goal_index").data);
        let flags = |n: &str| &get(&t, n).data;
        let (collided, success, done, mode) = (
            flags("collided"),
            flags("success"),
            flags("done"),
            flags("mode"),
        );
        let mut worst = 0.0f32;
        let mut seen = [false; 3]; // some step collided, succeeded, crossed
        for e in 0..episodes {
            let j = Vec2::new(jitter[2 * e], jitter[2 * e + 1]);
            let mut env = PointMass::new(goal_index[e] as usize, j).unwrap();
            let o0 = &obs[e * (steps + 1) * OBS_DIM..][..OBS_DIM];
            assert_eq!(env.obs().as_slice(), o0, "episode {e}: start observation");
            for k in 0..steps {
                let a = &actions.data[(e * steps + k) * ACTION_DIM..][..ACTION_DIM];
                let r = env.step([a[0], a[1]]);
                let want = &obs[(e * (steps + 1) + k + 1) * OBS_DIM..][..OBS_DIM];
                for (x, y) in r.obs.iter().zip(want) {
                    worst = worst.max((x - y).abs());
                }
                let i = e * steps + k;
                let at = format!("episode {e} step {k}");
                assert_eq!(r.collided, collided[i] != 0.0, "{at}: collided");
                assert_eq!(r.success, success[i] != 0.0, "{at}: success");
                assert_eq!(r.done, done[i] != 0.0, "{at}: done");
                assert_eq!(env.mode.code(), mode[i], "{at}: mode");
                seen[0] |= r.collided;
                seen[1] |= r.success;
                seen[2] |= env.mode != Mode::None;
            }
        }
        assert!(
            worst <= 1e-6,
            "observations differ from Python by up to {worst}"
        );
        assert_eq!(
            seen, [true; 3],
            "the trace should exercise collision, success and a crossing"
        );
    }

    #[test]
    fn straight_up_hits_the_obstacle() {
        let mut env = PointMass::new(1, Vec2::ZERO).unwrap();
        let mut r = env.step([0.0, 1.0]);
        while !r.done {
            r = env.step([0.0, 5.0]); // clamped to 1
        }
        assert!(r.collided && !r.success);
        assert!(env.steps < MAX_STEPS);
        assert_eq!(env.mode, Mode::None);
    }

    #[test]
    fn going_around_the_left_reaches_the_goal() {
        let mut env = PointMass::new(0, Vec2::ZERO).unwrap();
        let waypoints = [Vec2::new(-0.65, 0.0), GOALS[0]];
        let mut w = 0;
        while !env.done() {
            if w == 0 && env.pos.y >= -0.05 {
                w = 1;
            }
            let d = waypoints[w] - env.pos;
            let v_des = d.normalize_or_zero() * (3.0 * d.length()).min(1.0);
            let a = (v_des - env.vel * DAMPING) / ACCEL_GAIN;
            env.step(a.to_array());
        }
        assert!(env.success, "{env:?}");
        assert_eq!(env.mode, Mode::Left);
    }

    #[test]
    fn bad_goal_index_is_an_error() {
        assert!(PointMass::new(4, Vec2::ZERO).is_err());
        assert!(goal_state(7).is_err());
        assert_eq!(goal_state(2).unwrap(), [0.15, 1.0, 0.0, 0.0]);
    }

    #[test]
    fn svg_draws_every_trajectory() {
        let trajs = vec![
            (
                vec![START, Vec2::new(-0.6, 0.0), GOALS[0]],
                true,
                Mode::Left,
            ),
            (
                vec![START, Vec2::new(0.6, 0.0), GOALS[2]],
                false,
                Mode::Right,
            ),
        ];
        let svg = trajectories_svg(&trajs, &GOALS, (OBSTACLE_CENTER, OBSTACLE_RADIUS));
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<polyline").count(), 2);
        assert_eq!(svg.matches("stroke-dasharray").count(), 1);
        assert!(svg.contains("2 episodes, 1 reached the goal"));
    }
}
