// Camera helpers shared by the shaders that map pixels to view rays (included with
// `//#include camera.wgsl`; runtime.py preprocess). The including shader declares a uniform `p`
// with proj: array<vec4<f32>, 4> (view -> clip, rows), c2w: array<vec4<f32>, 3> (camera -> world
// rotation, rows), width and height (the frame's, f32 or u32) and ortho: u32.

fn rot(m: array<vec4<f32>, 3>, v: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(dot(m[0].xyz, v), dot(m[1].xyz, v), dot(m[2].xyz, v));
}

// core/io/camera.py unproject_point: the view point at pixel (px, py) and view depth d
fn unproject_depth(px: f32, py: f32, d: f32) -> vec3<f32> {
    let nx = px * (2.0 / f32(p.width)) - 1.0;
    let ny = 1.0 - py * (2.0 / f32(p.height));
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

// environment.py mirror_direction: world mirror direction of the view ray through pixel (px, py)
// about the world normal n
fn mirror_direction(px: f32, py: f32, n: vec3<f32>) -> vec3<f32> {
    var vr = vec3<f32>(0.0, 0.0, -1.0);
    if (p.ortho == 0u) { vr = unproject_depth(px, py, 1.0); }
    let d = rot(p.c2w, vr);
    return d - 2.0 * dot(d, n) * n;
}
