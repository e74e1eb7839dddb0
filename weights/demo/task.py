"""The demo task: a point mass in the plane that must reach a goal past a disc.

Twin of `src/sim.rs` (Rust). Both compute in float32 with the same operations
in the same order, so a fixed action sequence gives the same observations in
both languages (tests/fixtures/demo/sim_trace.safetensors checks this).

Layout (world units):
    start     (0, -1) plus a caller-chosen jitter (uniform in +-START_JITTER
              per axis when drawn by make_data.py / rollout.py)
    goals     (-0.45, 1), (-0.15, 1), (0.15, 1), (0.45, 1)   (index 0..3)
    obstacle  disc of radius 0.35 at (0, 0), right between start and goals

Observation S = 4: [px, py, vx, vy].  Action A = 2: acceleration command.

One step (dt = 0.1), float32, in this order:
    a  = clip(action, -1, 1)                  per axis
    v  = v * 0.8 + a * 0.25                   DAMPING = 0.8, ACCEL_GAIN = 2.5 * dt = 0.25
    p  = p + v * 0.1                          DT = 0.1
    steps += 1
    collided |= |p - c|^2 < r^2               (x*x + y*y, r^2 = f32(0.35) * f32(0.35))
    mode: at the first step whose new py >= 0 while the previous py < 0,
          mode = left if new px < 0 else right (stays none otherwise)
    success |= not collided and |p - g|^2 <= tol^2   (tol = 0.1)
    done = collided or success or steps >= MAX_STEPS (60)
The flags are sticky; stepping after `done` keeps integrating the dynamics.
With a = 1 held, the speed tends to 0.25 / 0.2 = 1.25 units per second.

The goal handed to the policy is a goal *state* of dimension S:
[gx, gy, 0, 0] (BESO's goals share the state embedding).

Why no goal at x = 0: BESO's goal dropout zeroes goal features in scaled
space, and scaled 0 is the data mean, x ~ 0 by symmetry. A goal there would
be confused with every other goal whose gx was dropped during training.
"""

import numpy as np

F32 = np.float32

DT = F32(0.1)
DAMPING = F32(0.8)
ACCEL_GAIN = F32(0.25)
ACTION_LIMIT = F32(1.0)
OBS_DIM = 4
ACTION_DIM = 2
START = np.array([0.0, -1.0], dtype=F32)
START_JITTER = F32(0.05)
GOALS = np.array([[-0.45, 1.0], [-0.15, 1.0], [0.15, 1.0], [0.45, 1.0]], dtype=F32)
OBSTACLE_CENTER = np.array([0.0, 0.0], dtype=F32)
OBSTACLE_RADIUS = F32(0.35)
GOAL_TOLERANCE = F32(0.1)
MAX_STEPS = 60

MODE_NONE, MODE_LEFT, MODE_RIGHT = "none", "left", "right"
# Numeric codes used in fixtures: none 0, left -1, right +1.
MODE_CODE = {MODE_NONE: 0.0, MODE_LEFT: -1.0, MODE_RIGHT: 1.0}


def _len2(d):
    """x*x + y*y in float32 (the same order as glam's Vec2::length_squared)."""
    return F32(d[0] * d[0]) + F32(d[1] * d[1])


def goal_state(goal_index):
    """The goal given to the policy: [gx, gy, 0, 0] (float32, shape (4,))."""
    g = GOALS[goal_index]
    return np.array([g[0], g[1], 0.0, 0.0], dtype=F32)


def draw_jitter(rng):
    """Start jitter uniform in [-START_JITTER, START_JITTER]^2 (float32)."""
    return rng.uniform(-START_JITTER, START_JITTER, size=2).astype(F32)


class PointMass:
    """The environment. `reset` takes the start jitter and goal index from the caller."""

    def __init__(self, goal_index=0, jitter=(0.0, 0.0)):
        self.reset(goal_index, jitter)

    def reset(self, goal_index, jitter=(0.0, 0.0)):
        if not 0 <= goal_index < len(GOALS):
            raise ValueError(f"goal_index {goal_index} out of range 0..{len(GOALS) - 1}")
        self.goal_index = int(goal_index)
        self.goal = GOALS[goal_index].copy()
        self.pos = START + np.asarray(jitter, dtype=F32)
        self.vel = np.zeros(2, dtype=F32)
        self.steps = 0
        self.collided = False
        self.success = False
        self.mode = MODE_NONE
        return self.obs()

    def obs(self):
        return np.array([self.pos[0], self.pos[1], self.vel[0], self.vel[1]], dtype=F32)

    def goal_state(self):
        return goal_state(self.goal_index)

    @property
    def done(self):
        return self.collided or self.success or self.steps >= MAX_STEPS

    def step(self, action):
        """Advances one step; returns (obs, collided, success, done)."""
        a = np.clip(np.asarray(action, dtype=F32).reshape(2), -ACTION_LIMIT, ACTION_LIMIT).astype(F32)
        self.vel = (self.vel * DAMPING + a * ACCEL_GAIN).astype(F32)
        prev_y = self.pos[1]
        self.pos = (self.pos + self.vel * DT).astype(F32)
        self.steps += 1
        if _len2(self.pos - OBSTACLE_CENTER) < OBSTACLE_RADIUS * OBSTACLE_RADIUS:
            self.collided = True
        if self.mode == MODE_NONE and prev_y < 0 and self.pos[1] >= 0:
            self.mode = MODE_LEFT if self.pos[0] < 0 else MODE_RIGHT
        if not self.collided and _len2(self.pos - self.goal) <= GOAL_TOLERANCE * GOAL_TOLERANCE:
            self.success = True
        return self.obs(), self.collided, self.success, self.done
