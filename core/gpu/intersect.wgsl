// Intersect (SDK ffx_sssr_intersect.h, ffx_sssr_common.h), one invocation per ray of the ray list,
// mirroring core/passes/intersect.py's three kernels in one pass as FFX has it:
// - set-up (_ray_setup_kernel): origin (pixel centre, march depth of the start mip), GGX VNDF
//   reflection (core/passes/vndf.py sample_reflection_disk, FFX tangent frame) folded above the
//   horizon (_above_horizon), the end point kept in front of the camera (half the origin's clip w),
//   screen-space direction (px, py, zm), environment light (constant world colour);
// - Hi-Z traversal (tests/reference/hiz.py, the one-ray form of the CPU lanes): FFX's march over
//   the stacked pyramid, the march stopping as soon as it leaves the screen;
// - validation (_validate_kernel): self-hit (within 2 pixels, on the origin's plane), sky texel on
//   mip 1, back face, thickness along the hit texel's normal from its tangent plane, the
//   screen-edge fade of cfg.screen_edge_fade; not the mirror rays' silhouette walk and hit
//   refinement (chain.py GPU_TRACE: such settings run on Numba); radiance
//   lerp(environment, hit texel, confidence), ray length with the depth clamped to the clip end,
//   and the quad copies.
// Screen space is (px, py, zm): continuous pixel coordinates, row 0 at the top, zm = 1/d
// (perspective) or -d (orthographic). Arithmetic is float32 (the CPU pass: float64), so a ray can
// end a texel away where it grazes a cell boundary; tests/gpu/test_intersect.py bounds that.

struct Params {
    proj: array<vec4<f32>, 4>,      // view -> clip, rows
    n_to_view: array<vec4<f32>, 3>, // world normal -> view, rows
    c2w: array<vec4<f32>, 3>,       // camera -> world rotation, rows
    env: vec4<f32>,                 // world light (rgb) for misses
    mip_offsets: array<vec4<u32>, 4>,  // start of mip m in pyr: [m / 4][m % 4]
    width: f32,
    height: f32,
    clip_end: f32,
    thickness: f32,      // depth_thickness
    mirror_alpha: f32,   // MIRROR_ALPHA
    sky_test: f32,       // march depth <= this is sky
    stride: u32,         // pyramid row stride (mip-0 width)
    levels: u32,
    ortho: u32,
    most_detailed: u32,  // most_detailed_mip
    max_mip: u32,        // coarsest mip the march climbs to
    max_iter: u32,       // max_traversal_iterations
    flag_words: u32,     // u32 words per row of the packed classification flags
    edge_fade: f32,      // screen_edge_fade: FFX's vignette border, share of the height (0 = none)
    fp0: f32,            // world width of a pixel at view depth d: fp0 + fp1 d (intersect.py _footprint)
    fp1: f32,
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> pyr: array<f32>;
@group(0) @binding(2) var<storage, read> rays: array<u32>;       // (row << 16) | col
@group(0) @binding(3) var<storage, read> counters: array<u32>;   // [0]: rays in the list
@group(0) @binding(4) var<storage, read> normal: array<f32>;     // (H, W, 3) world
@group(0) @binding(5) var<storage, read> alpha: array<f32>;      // (H, W) GGX alpha
@group(0) @binding(6) var<storage, read> radiance: array<f32>;   // (H, W, 3) the lit frame
@group(0) @binding(7) var<storage, read> flags: array<u32>;      // classification, a byte a pixel
@group(0) @binding(8) var<storage, read> disk: array<f32>;       // (128, 128, 2) blue_noise.wgsl
@group(0) @binding(9) var<storage, read_write> out_rad: array<f32>;   // (H, W, 3)
@group(0) @binding(10) var<storage, read_write> out_len: array<f32>;  // (H, W)
@group(0) @binding(11) var<storage, read_write> out_conf: array<f32>; // (H, W)
@group(0) @binding(12) var<storage, read_write> out_hit: array<f32>;  // (H, W, 2) (col, row)
@group(0) @binding(13) var<storage, read_write> out_ray: array<f32>;  // (N, 4) end px, py, zm; iterations

const BIG: f32 = 1e30;
const SELF_HIT_PX: f32 = 2.0;
const SELF_PLANE: f32 = 0.25;  // intersect.py _SELF_PLANE: pixel footprints from the origin's plane
const UV_OFFSET: f32 = 0.005;
const MIN_HORIZON_COS: f32 = 0.01;
const MIN_VZ: f32 = 1e-4;
const MIN_SCREEN_DIR: f32 = 1e-3;
const COPY_H: u32 = 16u;
const COPY_V: u32 = 32u;
const COPY_D: u32 = 64u;

fn mip_offset(m: u32) -> u32 {
    return p.mip_offsets[m >> 2u][m & 3u];
}

fn rot(m: array<vec4<f32>, 3>, v: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(dot(m[0].xyz, v), dot(m[1].xyz, v), dot(m[2].xyz, v));
}

// core/io/camera.py unproject_point with march depth zm (intersect.py _unproject)
fn unproject(px: f32, py: f32, zm: f32) -> vec3<f32> {
    var d: f32;
    if (p.ortho != 0u) { d = -zm; } else { d = 1.0 / max(zm, 1e-30); }
    let nx = px * (2.0 / p.width) - 1.0;
    let ny = 1.0 - py * (2.0 / p.height);
    let z = -d;
    let P = p.proj;
    let a00 = P[0].x - nx * P[3].x;
    let a01 = P[0].y - nx * P[3].y;
    let a10 = P[1].x - ny * P[3].x;
    let a11 = P[1].y - ny * P[3].y;
    let b0 = nx * (P[3].z * z + P[3].w) - (P[0].z * z + P[0].w);
    let b1 = ny * (P[3].z * z + P[3].w) - (P[1].z * z + P[1].w);
    let det = a00 * a11 - a01 * a10;
    if (abs(det) <= 1e-30) { return vec3<f32>(0.0, 0.0, z); }
    let r = 1.0 / det;
    return vec3<f32>((b0 * a11 - a01 * b1) * r, (a00 * b1 - b0 * a10) * r, z);
}

// view point -> (px, py, zm); the caller keeps clip w > 0 (intersect.py _project)
fn project(v: vec3<f32>) -> vec3<f32> {
    let P = p.proj;
    let cx = dot(P[0].xyz, v) + P[0].w;
    let cy = dot(P[1].xyz, v) + P[1].w;
    let cw = dot(P[3].xyz, v) + P[3].w;
    let iw = 1.0 / cw;
    var zm: f32;
    if (p.ortho != 0u) { zm = v.z; } else { zm = 1.0 / max(-v.z, 1e-30); }
    return vec3<f32>((cx * iw + 1.0) * 0.5 * p.width, (1.0 - cy * iw) * 0.5 * p.height, zm);
}

// core/passes/vndf.py sample_reflection_disk: reflected view-space direction, unit
fn sample_reflection(v_in: vec3<f32>, n_in: vec3<f32>, a: f32, p1_in: f32, p2_in: f32) -> vec3<f32> {
    var v = v_in;
    let vl = length(v);
    if (vl < 1e-30) { v = vec3<f32>(0.0, 0.0, -1.0); } else { v = v / vl; }
    var n = n_in;
    let nl = length(n);
    if (nl < 1e-12) { n = -v; } else { n = n / nl; }
    var u: vec3<f32>;
    if (n.z != 0.0) {
        let r = 1.0 / sqrt(n.y * n.y + n.z * n.z);
        u = vec3<f32>(0.0, -n.z * r, n.y * r);
    } else {
        let r = 1.0 / sqrt(n.x * n.x + n.y * n.y);
        u = vec3<f32>(n.y * r, -n.x * r, 0.0);
    }
    let b = cross(n, u);
    var e = vec3<f32>(-dot(u, v), -dot(b, v), max(-dot(n, v), MIN_VZ));
    e = e / length(e);
    var m = vec3<f32>(0.0, 0.0, 1.0);
    if (!(a < p.mirror_alpha)) {
        let h = normalize(vec3<f32>(a * e.x, a * e.y, e.z));
        let lensq = h.x * h.x + h.y * h.y;
        var t1 = vec3<f32>(1.0, 0.0, 0.0);
        if (lensq > 0.0) {
            let il = 1.0 / sqrt(lensq);
            t1 = vec3<f32>(-h.y * il, h.x * il, 0.0);
        }
        let t2 = cross(h, t1);
        let p1 = p1_in;
        let sw = 0.5 * (1.0 + h.z);
        let p2 = (1.0 - sw) * sqrt(max(0.0, 1.0 - p1 * p1)) + sw * p2_in;
        let p3 = sqrt(max(0.0, 1.0 - p1 * p1 - p2 * p2));
        let nh = p1 * t1 + p2 * t2 + p3 * h;
        m = vec3<f32>(a * nh.x, a * nh.y, max(0.0, nh.z));
        let ml = length(m);
        if (ml < 1e-30) { m = vec3<f32>(0.0, 0.0, 1.0); } else { m = m / ml; }
    }
    let lt = 2.0 * dot(e, m) * m - e;
    let l = lt.x * u + lt.y * b + lt.z * n;
    let ll = length(l);
    if (ll < 1e-30) { return n; }
    return l / ll;
}

// intersect.py _above_horizon: a direction into the surface mirrored in its tangent plane
fn above_horizon(l_in: vec3<f32>, n_in: vec3<f32>) -> vec3<f32> {
    var l = l_in;
    let nl = length(n_in);
    if (nl < 1e-12 || dot(l, n_in) >= MIN_HORIZON_COS * nl) { return l; }
    let n = n_in / nl;
    var d = dot(l, n);
    if (d < 0.0) {
        l = l - 2.0 * d * n;
        d = -d;
    }
    if (d < MIN_HORIZON_COS) { l = l + (MIN_HORIZON_COS - d) * n; }
    let ll = length(l);
    if (ll < 1e-12) { return n; }
    return l / ll;
}

fn on_screen(q: vec3<f32>) -> bool {
    return q.x >= 0.0 && q.x < p.width && q.y >= 0.0 && q.y < p.height;
}

struct March {
    end: vec3<f32>,
    iters: u32,
    on: bool,
}

// tests/reference/hiz.py hiz_traverse (FFX's Hi-Z march), from o along d starting at mip md
fn traverse(o: vec3<f32>, d: vec3<f32>, md: u32) -> March {
    // No screen direction: a miss without marching. The CPU pass's bound is 1e-9 px; float32
    // pixel positions carry about 1e-5 px of rounding, so the bound here is 1e-3 px (such a ray
    // stays inside its own pixel, which the self-hit guard rejects anyway).
    if (abs(d.x) < MIN_SCREEN_DIR && abs(d.y) < MIN_SCREEN_DIR) { return March(o, 0u, false); }
    let ix = select(BIG, 1.0 / d.x, d.x != 0.0);
    let iy = select(BIG, 1.0 / d.y, d.y != 0.0);
    let cell0 = f32(1u << md);
    let offx = select(-UV_OFFSET * cell0, UV_OFFSET * cell0, d.x >= 0.0);
    let offy = select(-UV_OFFSET * cell0, UV_OFFSET * cell0, d.y >= 0.0);
    let fox = select(0.0, 1.0, d.x >= 0.0);
    let foy = select(0.0, 1.0, d.y >= 0.0);
    let tx0 = ((floor(o.x / cell0) + fox) * cell0 + offx - o.x) * ix;
    let ty0 = ((floor(o.y / cell0) + foy) * cell0 + offy - o.y) * iy;
    var t = min(tx0, ty0);
    let iz = select(BIG, 1.0 / d.z, d.z != 0.0);
    var q = o + t * d;
    var mip = i32(md);
    var i = 0u;
    loop {
        if (!(mip >= i32(md) && i < p.max_iter)) { break; }
        if (!on_screen(q)) { return March(q, i, false); }
        let um = u32(mip);
        let icx = u32(q.x) >> um;
        let icy = u32(q.y) >> um;
        let s = pyr[mip_offset(um) + icy * p.stride + icx];
        let cell = f32(1u << um);
        let tx = ((f32(icx) + fox) * cell + offx - o.x) * ix;
        let ty = ((f32(icy) + foy) * cell + offy - o.y) * iy;
        let tz = select(BIG, (s - o.z) * iz, d.z < 0.0);
        let tmin = min(min(tx, ty), tz);
        let above = s < q.z;
        if (above) { t = tmin; }
        q = o + t * d;
        let skipped = above && tmin != tz;
        if (skipped) { mip = min(mip + 1, i32(p.max_mip)); } else { mip = mip - 1; }
        i += 1u;
    }
    return March(q, i, on_screen(q));
}

fn smoothstep_(e0: f32, e1: f32, x: f32) -> f32 {
    if (e1 <= e0) { return select(0.0, 1.0, x >= e1); }
    let t = clamp((x - e0) / (e1 - e0), 0.0, 1.0);
    return t * t * (3.0 - 2.0 * t);
}

// FFX's screen-edge fade: 1 inside a border of edge_fade x the height on each side; 0: no fade
// (intersect.py _vignette)
fn vignette(hx: f32, hy: f32) -> f32 {
    if (p.edge_fade <= 0.0) { return 1.0; }
    let u = hx * (1.0 / p.width);
    let v = hy * (1.0 / p.height);
    let fx = p.edge_fade * p.height / p.width;
    let fy = p.edge_fade;
    if (u >= fx && u <= 1.0 - fx && v >= fy && v <= 1.0 - fy) { return 1.0; }
    return smoothstep_(0.0, fx, u) * (1.0 - smoothstep_(1.0 - fx, 1.0, u))
        * smoothstep_(0.0, fy, v) * (1.0 - smoothstep_(1.0 - fy, 1.0, v));
}

fn normal_at(row: u32, col: u32) -> vec3<f32> {
    let i = 3u * (row * u32(p.width) + col);
    return vec3<f32>(normal[i], normal[i + 1u], normal[i + 2u]);
}

// intersect.py _on_own_plane: the texel centre S (view) lies on the tangent plane of the origin
// (view point v, view normal nv) within SELF_PLANE pixel footprints: a self-hit
fn on_own_plane(v: vec3<f32>, nv: vec3<f32>, S: vec3<f32>) -> bool {
    let dist = abs(dot(nv, S - v));
    return dist <= SELF_PLANE * (p.fp0 + p.fp1 * max(-S.z, 0.0)) * length(nv);
}

// FFX_SSSR_ValidateHit with the CPU pass's thickness measure and self-hit guard (intersect.py
// _validate_kernel: within FFX's 2-pixel guard only a texel on the origin's plane is a self-hit)
fn confidence(o: vec3<f32>, v: vec3<f32>, nv: vec3<f32>, h: March) -> f32 {
    if (!h.on) { return 0.0; }
    let q = h.end;
    let near = abs(q.x - o.x) < SELF_HIT_PX && abs(q.y - o.y) < SELF_HIT_PX;
    let hix = u32(q.x);
    let hiy = u32(q.y);
    let mip1 = select(0u, 1u, p.levels > 1u);
    let s1 = pyr[mip_offset(mip1) + (hiy >> mip1) * p.stride + (hix >> mip1)];
    if (!(s1 > p.sky_test)) { return 0.0; }
    let P = unproject(q.x, q.y, q.z);
    let nw = normal_at(hiy, hix);
    if (dot(nw, rot(p.c2w, P - v)) > 0.0) { return 0.0; }  // back face
    let s0 = pyr[hiy * p.stride + hix];
    if (!(s0 > p.sky_test)) { return 0.0; }
    let S = unproject(f32(hix) + 0.5, f32(hiy) + 0.5, s0);
    if (near && on_own_plane(v, nv, S)) { return 0.0; }
    let m = rot(p.n_to_view, nw);
    var dist: f32;
    if (dot(m, m) > 0.25) { dist = abs(dot(m, P - S)); } else { dist = length(S - P); }
    let c = 1.0 - smoothstep_(0.0, p.thickness, dist);
    return vignette(q.x, q.y) * c * c;
}

// intersect.py _ray_length: world distance to where the march stopped, depth clamped to the clip end
fn ray_length(v: vec3<f32>, q: vec3<f32>) -> f32 {
    var zs: f32;
    if (p.ortho != 0u) { zs = min(max(q.z, -p.clip_end), -1e-6); } else { zs = max(q.z, 1.0 / p.clip_end); }
    let T = unproject(q.x, q.y, zs);
    let len = length(rot(p.c2w, T - v));
    return select(0.0, len, len < 3.0e38);
}

fn write_pixel(row: u32, col: u32, c: vec3<f32>, len: f32, conf: f32, hit: vec2<f32>) {
    let i = row * u32(p.width) + col;
    out_rad[3u * i] = c.x;
    out_rad[3u * i + 1u] = c.y;
    out_rad[3u * i + 2u] = c.z;
    out_len[i] = len;
    out_conf[i] = conf;
    out_hit[2u * i] = hit.x;
    out_hit[2u * i + 1u] = hit.y;
}

@compute @workgroup_size(64)
fn intersect(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) li: u32) {
    let k = (wg.y * nwg.x + wg.x) * 64u + li;
    if (k >= counters[0]) { return; }
    let packed = rays[k];
    let row = packed >> 16u;
    let col = packed & 0xFFFFu;
    let w = u32(p.width);
    let pix = row * w + col;
    let a = alpha[pix];
    let md = min(select(p.most_detailed, 0u, a < p.mirror_alpha), p.max_mip);
    let o = vec3<f32>(f32(col) + 0.5, f32(row) + 0.5, pyr[mip_offset(md) + (row >> md) * p.stride + (col >> md)]);
    let v = unproject(o.x, o.y, o.z);
    let nv = rot(p.n_to_view, normal_at(row, col));
    let ni = 2u * ((row & 127u) * 128u + (col & 127u));
    var sv = v;
    if (p.ortho != 0u) { sv = vec3<f32>(0.0, 0.0, -1.0); }  // orthographic view rays are parallel to -Z
    let l = above_horizon(sample_reflection(sv, nv, a, disk[ni], disk[ni + 1u]), nv);
    let w0 = dot(p.proj[3].xyz, v) + p.proj[3].w;
    let wl = dot(p.proj[3].xyz, l);
    var s = 1.0;
    if (wl < 0.0) { s = min(1.0, 0.5 * w0 / (-wl)); }
    let d = project(v + s * l) - o;
    let h = traverse(o, d, md);
    out_ray[4u * k] = h.end.x;
    out_ray[4u * k + 1u] = h.end.y;
    out_ray[4u * k + 2u] = h.end.z;
    out_ray[4u * k + 3u] = f32(h.iters);
    let conf = confidence(o, v, nv, h);
    var hit_c = vec3<f32>(0.0);
    var hit = vec2<f32>(0.0);  // read back as NaN where confidence is 0
    if (conf > 0.0) {
        let hi = 3u * (u32(h.end.y) * w + u32(h.end.x));
        hit_c = vec3<f32>(radiance[hi], radiance[hi + 1u], radiance[hi + 2u]);
        hit = h.end.xy;
    }
    let env = p.env.xyz;
    let c = env + (hit_c - env) * conf;
    let len = ray_length(v, h.end);
    write_pixel(row, col, c, len, conf, hit);
    let f = (flags[row * p.flag_words + (col >> 2u)] >> (8u * (col & 3u))) & 0xFFu;
    if ((f & COPY_H) != 0u) { write_pixel(row, col ^ 1u, c, len, conf, hit); }
    if ((f & COPY_V) != 0u) { write_pixel(row ^ 1u, col, c, len, conf, hit); }
    if ((f & COPY_D) != 0u) { write_pixel(row ^ 1u, col ^ 1u, c, len, conf, hit); }
}
