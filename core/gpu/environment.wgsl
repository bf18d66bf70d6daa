// The captured world map's lookups (core/passes/environment.py), shared by the intersect (the
// rays' fallback) and the composite (the rough pixels' fill); included with
// `//#include environment.wgsl` (runtime.py preprocess). The including shader declares:
// - a uniform `p` with env: vec4<f32> (the flat world's light), env_level: array<vec4<u32>, 8>
//   (captured map level k: start in env_tex, width, height, 0), env_pole: array<vec4<f32>, 16>
//   (level k's top (+Z) pole value at [2k], bottom (-Z) at [2k + 1]), env_levels: u32 (0: the
//   flat world), env_scale: f32 (environment_intensity), env_clamp: f32 (radiance_clamp);
// - `env_tex`: array<f32>, the prefiltered levels' RGB texels (intersect.py GpuEnvironment);
// - the constants PI and F32_MAX.

// environment.py _ATAN: atan(t) on [0, 1], odd polynomial (7e-9 rad; in float32 a few ulp)
const ATAN_C = array<f32, 9>(0.9999998711420851, -0.33332523886426335, 0.1998488289610951, -0.14154793771253737,
                             0.10477494888114912, -0.0719429431010612, 0.03934437200548147, -0.014151713435117693,
                             0.0023979803622544496);

// environment.py _atan2: atan2(y, x) for finite y, x (0 for (0, 0))
fn atan2_(y: f32, x: f32) -> f32 {
    let ax = abs(x);
    let ay = abs(y);
    let hi = max(ax, ay);
    if (!(hi > 0.0)) { return 0.0; }
    let t = min(ax, ay) / hi;
    let t2 = t * t;
    let c = ATAN_C;
    var a = t * (c[0] + t2 * (c[1] + t2 * (c[2] + t2 * (c[3] + t2 * (c[4] + t2 * (c[5] + t2 * (c[6] + t2 * (
        c[7] + t2 * c[8]))))))));
    if (ay > ax) { a = 0.5 * PI - a; }
    if (x < 0.0) { a = PI - a; }
    return select(a, -a, y < 0.0);
}

// environment.py direction_to_uv: equirect (u, v) of a world direction; zero or non-finite: the +X
// horizon (0.5, 0.5)
fn direction_to_uv(d: vec3<f32>) -> vec2<f32> {
    let ax = abs(d.x);
    let ay = abs(d.y);
    let az = abs(d.z);
    if (!(max(max(ax, ay), az) < 1e18)) { return vec2<f32>(0.5, 0.5); }  // the squares below stay finite
    let rxy = sqrt(d.x * d.x + d.y * d.y);
    if (!(rxy + az > 1e-30)) { return vec2<f32>(0.5, 0.5); }
    var u = 0.5 - atan2_(d.y, d.x) * (0.5 / PI);
    u -= floor(u);
    if (!(u < 1.0)) { u = 0.0; }  // u just below 0 rounds to 1.0 after the floor
    return vec2<f32>(u, atan2_(rxy, d.z) * (1.0 / PI));
}

fn env_texel(i: u32) -> vec3<f32> {
    return vec3<f32>(env_tex[i], env_tex[i + 1u], env_tex[i + 2u]);
}

// environment.py _bilinear: level k at (u, v), bilinear, wrapped in u (the seam), towards the pole
// value within half a row of a pole
fn env_bilinear(k: u32, uv: vec2<f32>) -> vec3<f32> {
    let lv = p.env_level[k];
    let w = i32(lv.y);
    let h = i32(lv.z);
    let x = uv.x * f32(w) - 0.5;
    let fx0 = floor(x);
    let fx = x - fx0;
    var x0 = i32(fx0);  // in [-1, w - 1] for u in [0, 1)
    if (x0 < 0) { x0 += w; } else if (x0 >= w) { x0 -= w; }
    let x1 = select(0, x0 + 1, x0 + 1 < w);
    let y = uv.y * f32(h) - 0.5;
    var pole = 0u;
    var t = 0.0;  // weight of the pole value: 1 at the pole, 0 from the first / last row's centre on
    var fy = 0.0;
    var r0 = 0;
    var r1 = 0;
    if (y < 0.0) {
        t = min(1.0, -2.0 * y);
    } else if (y > f32(h) - 1.0) {
        r0 = h - 1;
        r1 = h - 1;
        pole = 1u;
        t = min(1.0, 2.0 * (y - (f32(h) - 1.0)));
    } else {
        r0 = min(i32(y), h - 1);
        r1 = min(r0 + 1, h - 1);
        fy = y - f32(r0);
    }
    let a0 = env_texel(lv.x + u32(r0 * w + x0) * 3u);
    let a1 = env_texel(lv.x + u32(r0 * w + x1) * 3u);
    let b0 = env_texel(lv.x + u32(r1 * w + x0) * 3u);
    let b1 = env_texel(lv.x + u32(r1 * w + x1) * 3u);
    let top = a0 + (a1 - a0) * fx;
    let val = top + (b0 + (b1 - b0) * fx - top) * fy;
    return val + (p.env_pole[2u * k + pole].xyz - val) * t;
}

// environment.py sample: along world direction d for a lobe of perceptual roughness, x the scale,
// clamped to [0, clamp]. Texels are at most environment.TEXEL_MAX (1e30) and the scale at most
// 1000, but the product is tested before it is formed all the same.
fn env_sample(d: vec3<f32>, roughness: f32) -> vec3<f32> {
    if (p.env_levels == 0u) { return p.env.xyz; }
    let uv = direction_to_uv(d);
    let top = p.env_levels - 1u;
    var t = 0.0;
    if (roughness * f32(top) > 0.0) { t = min(roughness * f32(top), f32(top)); }  // NaN: 0
    let k = u32(t);
    let f = t - f32(k);
    var c = env_bilinear(k, uv);
    if (f > 0.0 && k < top) { c = c + (env_bilinear(k + 1u, uv) - c) * f; }
    let s = p.env_scale;
    var out = vec3<f32>(0.0);
    for (var i = 0u; i < 3u; i++) {
        var v = c[i];
        if (!(v > 0.0)) { v = 0.0; }  // also NaN
        if (s > 1.0 && v > F32_MAX / s) { v = p.env_clamp; } else { v = min(v * s, p.env_clamp); }
        out[i] = v;
    }
    return out;
}
