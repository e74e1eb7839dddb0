// @needs activations.wgsl (prepended by gpu/kernels.rs)
// CleanDiffuser PearceMlp's glue around its GEMMs (nn_diffusion/
// pearcemlp.py), one invocation per output element (modes 0, 2) or per
// (row, group) (mode 1):
//   mode 2: in0 = [x_emb, t_emb, flatten(cond)]: a row r, b time row
//           p.t_row, c the condition net's To frames of row r (zeros for
//           rows at or past cond_rows: CFG's null condition);
//   mode 0: in = [a / div, x, t] with div 1.414 (or 1 for the head's input),
//           b the network input x, t the raw time p.t_raw;
//   mode 1: FCBlock's GroupNorm1d(c, 8, 4) + exact GELU over row r of a
//           (the GEMM output), affine weight then bias in b, then
//           + c / 1.414 (the residual nn_k / 1.414) when p.residual is 1.
// Divisions stay divisions: upstream divides by the literal 1.414.

struct Params {
    mode: u32,
    rows: u32,
    width: u32,     // output columns written (modes 0, 2); channels (mode 1)
    ld_out: u32,
    lda: u32,
    ldb: u32,
    ldc: u32,
    w: u32,         // mode 0: columns of a; mode 2: emb width; mode 1: groups
    act: u32,       // action columns (mode 0); frames To (mode 2)
    t_row: u32,
    cond_rows: u32,
    residual: u32,
    div: f32,
    t_raw: f32,
    eps: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> c: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

fn gelu(v: f32) -> f32 {
    return gelu4(vec4<f32>(v)).x;
}

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let e = gid.x + gid.y * nwg.x * 64u;
    // gid.z is 0 (grids are 2D). Adding it hides the mode from lavapipe's
    // uniform inlining (Mesa 22.3): when the first dispatch's mode drops
    // most of the code, it compiles a one-mode copy again at every bind.
    let mode = p.mode + gid.z;
    if (mode == 1u) {
        let groups = p.w;
        if (e >= p.rows * groups) {
            return;
        }
        let r = e / groups;
        let g = e % groups;
        let cg = p.width / groups;
        let base = r * p.lda + g * cg;
        var s = 0.0;
        for (var i = 0u; i < cg; i++) {
            s += a[base + i];
        }
        let mean = s / f32(cg);
        var q = 0.0;
        for (var i = 0u; i < cg; i++) {
            let d = a[base + i] - mean;
            q += d * d;
        }
        let rstd = 1.0 / sqrt(q / f32(cg) + p.eps);
        for (var i = 0u; i < cg; i++) {
            let ch = g * cg + i;
            // PyTorch's CPU kernel: x * scale + shift, scale = rstd * weight.
            let scale = rstd * b[ch];
            var v = gelu(a[base + i] * scale + (b[p.width + ch] - scale * mean));
            if (p.residual == 1u) {
                v += c[r * p.ldc + ch] / p.div;
            }
            y[r * p.ld_out + ch] = v;
        }
        return;
    }
    if (e >= p.rows * p.ld_out) {
        return;
    }
    let r = e / p.ld_out;
    let j = e % p.ld_out;
    var v = 0.0;
    if (mode == 0u) {
        if (j < p.w) {
            v = a[r * p.lda + j] / p.div;
        } else if (j < p.w + p.act) {
            v = b[r * p.ldb + j - p.w];
        } else if (j == p.w + p.act) {
            v = p.t_raw;
        }
    } else {
        let em = p.w;
        if (j < em) {
            v = a[r * p.lda + j];
        } else if (j < 2u * em) {
            v = b[p.t_row * p.ldb + j - em];
        } else if (j < p.width && r < p.cond_rows) {
            let k = j - 2u * em;
            v = c[(r * p.act + k / em) * p.ldc + k % em];
        }
    }
    y[e] = v;
}
