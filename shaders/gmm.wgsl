// The exact denoiser of a Gaussian mixture sum_k pi_k N(mu_k, s_k^2 I) in
// R^dim under Gaussian noise of std sigma: the posterior mean
//   D(x) = sum_k gamma_k(x) (mu_k + s_k^2 / (s_k^2 + sigma^2) (x - mu_k)),
//   gamma_k ∝ pi_k (s_k^2 + sigma^2)^(-dim/2) exp(-|x - mu_k|^2 / (2 (s_k^2 + sigma^2))).
// A network stand-in for testing solvers. One invocation per batch row.

const MAX_COMPONENTS: u32 = 64u;

struct Params {
    batch: u32,
    dim: u32,
    k: u32,
    x_off: u32,
    out_off: u32,
    _pad0: u32,
    _pad1: u32,
    _pad2: u32,
    sigma: f32,
    update_x: f32, // out = update_x * x + update_d * D (the fused solver step)
    update_d: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> mix: array<f32>; // pi[k], mu[k][dim], s[k]
@group(0) @binding(2) var<storage, read_write> state: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let b = gid.x + gid.y * nwg.x * 64u;
    if (b >= p.batch) {
        return;
    }
    let x0 = p.x_off + b * p.dim;
    let mu0 = p.k;
    let s0 = p.k + p.k * p.dim;
    let sig2 = p.sigma * p.sigma;
    var logit: array<f32, MAX_COMPONENTS>;
    var m = -3.4028235e38;
    for (var k = 0u; k < p.k; k++) {
        let v = mix[s0 + k] * mix[s0 + k] + sig2;
        var dist = 0.0;
        for (var j = 0u; j < p.dim; j++) {
            let c = state[x0 + j] - mix[mu0 + k * p.dim + j];
            dist += c * c;
        }
        let l = log(mix[k]) - 0.5 * f32(p.dim) * log(v) - dist / (2.0 * v);
        logit[k] = l;
        m = max(m, l);
    }
    var sum = 0.0;
    for (var k = 0u; k < p.k; k++) {
        let w = exp(logit[k] - m);
        logit[k] = w;
        sum += w;
    }
    // out may alias x: the distances are done, and element j of x is read
    // just before element j of out is written.
    for (var j = 0u; j < p.dim; j++) {
        let x = state[x0 + j];
        var acc = 0.0;
        for (var k = 0u; k < p.k; k++) {
            let s2 = mix[s0 + k] * mix[s0 + k];
            let mu = mix[mu0 + k * p.dim + j];
            acc += (logit[k] / sum) * (mu + s2 / (s2 + sig2) * (x - mu));
        }
        state[p.out_off + b * p.dim + j] = p.update_x * x + p.update_d * acc;
    }
}
