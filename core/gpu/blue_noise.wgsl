// Blue noise for the frame (FFX PrepareBlueNoiseTexture), mirroring core/passes/blue_noise.py's
// blue_noise_for_frame and core/passes/vndf.py's disk_table: the 128x128 two-channel tile shifted
// by the golden-ratio rotation frac(u + (frame & 255) phi), then Heitz 2018 step 3's polar map
// r = sqrt(u1), phi = 2 pi u2 to a point of the unit disk, once per texel so the intersect shader
// skips the sqrt, sin and cos per ray.

struct Params {
    shift: f32,   // frac((frame_index & 255) * golden ratio)
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read> tile: array<f32>;        // (128, 128, 2) in (0, 1)
@group(0) @binding(2) var<storage, read_write> disk: array<f32>;  // (128, 128, 2) unit-disk points

@compute @workgroup_size(64)
fn prepare(@builtin(global_invocation_id) id: vec3<u32>) {
    let i = id.x;
    if (i >= 128u * 128u) { return; }
    let u1 = fract(tile[2u * i] + p.shift);
    let u2 = fract(tile[2u * i + 1u] + p.shift);
    let r = sqrt(u1);
    // cos(2 pi u) = -cos(pi (2 u - 1)), likewise sin: the argument in [-pi, pi), where WGSL bounds
    // the error of sin and cos
    let phi = 3.141592653589793 * (2.0 * u2 - 1.0);
    disk[2u * i] = -r * cos(phi);
    disk[2u * i + 1u] = -r * sin(phi);
}
