//! The step API samplers are written against. A sampler never touches the
//! GPU: it records a short program of denoiser evaluations, linear updates
//! and noise draws over "slots" (vectors shaped like x). The runtime turns
//! the program into dispatches of one pass, for every chunk of the batch.

/// A vector the size of x [B, t, A] in the sampler's state buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Slot(pub u32);

#[derive(Clone, Debug, PartialEq)]
pub enum Op {
    /// `out = D(x, sigma)`: network, preconditioning and guidance.
    Denoise { x: Slot, sigma: f32, out: Slot },
    /// `out = sum coef * slot` (at most four terms; `out` may be an input).
    Combine { out: Slot, terms: Vec<(f32, Slot)> },
    /// `out = scale * N(0, 1)` from the engine's generator.
    Noise { out: Slot, draw: u32, scale: f32 },
}

/// Where a sampler's noise comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NoiseSource {
    /// The caller uploaded one draw per step: slots `first .. first + steps`.
    Given { first: u32, rows: u32 },
    /// Drawn on the GPU from the seed.
    Generated,
}

/// A recorded sampling run.
#[derive(Clone, Debug)]
pub struct Program {
    pub ops: Vec<Op>,
    pub slots: u32,
    noise: NoiseSource,
    draws: u32,
    scratch_noise: Option<Slot>,
}

/// Slot 0 is always x: it holds x_init on entry and x0 on exit.
pub const X: Slot = Slot(0);

impl Program {
    /// `reserved` slots after x are set aside (for given noise).
    pub fn new(noise: NoiseSource, reserved: u32) -> Self {
        Program {
            ops: Vec::new(),
            slots: 1 + reserved,
            noise,
            draws: 0,
            scratch_noise: None,
        }
    }

    /// A fresh scratch vector.
    pub fn slot(&mut self) -> Slot {
        self.slots += 1;
        Slot(self.slots - 1)
    }

    pub fn denoise(&mut self, x: Slot, sigma: f32, out: Slot) {
        self.ops.push(Op::Denoise { x, sigma, out });
    }

    /// `out = sum coef * slot`; longer sums are split left to right.
    pub fn combine(&mut self, out: Slot, terms: &[(f32, Slot)]) {
        assert!(!terms.is_empty());
        let mut rest = terms;
        let first = rest.len().min(4);
        self.ops.push(Op::Combine {
            out,
            terms: rest[..first].to_vec(),
        });
        rest = &rest[first..];
        while !rest.is_empty() {
            let n = rest.len().min(3);
            let mut t = vec![(1.0, out)];
            t.extend_from_slice(&rest[..n]);
            self.ops.push(Op::Combine { out, terms: t });
            rest = &rest[n..];
        }
    }

    /// Standard-normal draw number `row` (step i's draws are rows
    /// i * draws_per_step ..): the caller's row of `step_noise`, or a fresh
    /// draw keyed by (seed, batch row, draw counter).
    pub fn noise(&mut self, row: usize) -> Slot {
        match self.noise {
            NoiseSource::Given { first, rows } => {
                assert!((row as u32) < rows, "step_noise has too few rows");
                Slot(first + row as u32)
            }
            NoiseSource::Generated => {
                let out = match self.scratch_noise {
                    Some(s) => s,
                    None => {
                        let s = self.slot();
                        self.scratch_noise = Some(s);
                        s
                    }
                };
                // Draw 0 is x_init's; sampler draws count from 1.
                self.draws += 1;
                self.ops.push(Op::Noise {
                    out,
                    draw: self.draws,
                    scale: 1.0,
                });
                out
            }
        }
    }

    /// The ops with each solver update that is linear in (x, D) folded into
    /// the denoiser evaluation before it: `Denoise { x, out: d }` followed by
    /// `Combine { out: x, terms: [(a, x), (b, d)] }` becomes one evaluation
    /// writing `a x + b D` into x, when nothing reads `d` afterwards. Returns
    /// (op, fused update) pairs; unfused evaluations carry (0, 1).
    pub fn fused(&self) -> Vec<(Op, (f32, f32))> {
        let mut out = Vec::with_capacity(self.ops.len());
        let mut i = 0;
        while i < self.ops.len() {
            if let (Op::Denoise { x, sigma, out: d }, Some(Op::Combine { out: to, terms })) =
                (&self.ops[i], self.ops.get(i + 1))
            {
                if let [(a, s0), (b, s1)] = terms.as_slice() {
                    if to == x && s0 == x && s1 == d && d != x && !self.read_later(*d, i + 2) {
                        out.push((
                            Op::Denoise {
                                x: *x,
                                sigma: *sigma,
                                out: *x,
                            },
                            (*a, *b),
                        ));
                        i += 2;
                        continue;
                    }
                }
            }
            out.push((self.ops[i].clone(), (0.0, 1.0)));
            i += 1;
        }
        out
    }

    /// Whether `slot` is read from op `from` on before it is next written.
    fn read_later(&self, slot: Slot, from: usize) -> bool {
        for op in &self.ops[from..] {
            match op {
                Op::Denoise { x, out, .. } => {
                    if *x == slot {
                        return true;
                    }
                    if *out == slot {
                        return false;
                    }
                }
                Op::Combine { out, terms } => {
                    if terms.iter().any(|(_, s)| *s == slot) {
                        return true;
                    }
                    if *out == slot {
                        return false;
                    }
                }
                Op::Noise { out, .. } => {
                    if *out == slot {
                        return false;
                    }
                }
            }
        }
        false
    }

    /// Network evaluations this program makes.
    pub fn evaluations(&self) -> usize {
        self.ops
            .iter()
            .filter(|o| matches!(o, Op::Denoise { .. }))
            .count()
    }
}
