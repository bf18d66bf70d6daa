// Depth hierarchy (FFX DepthDownsample), mirroring core/passes/depth_pyramid.py: march depth
// zm = 1/d (perspective) or -d (orthographic), sky = the far plane; every texel of mip m the max
// of the 2x2 texels of mip m - 1 it covers (odd edges clamped: conservative). The mips are stacked
// in one flat buffer with the mip-0 row stride, at the CPU pass's offsets (stack_layout), so the
// intersect shader reads the CPU layout and the parity test compares the buffers directly.
// One dispatch per mip: `march` writes mip 0 from the depth, `reduce` each coarser mip.

struct Params {
    stride: u32,      // row stride (mip-0 width)
    ortho: u32,       // 1: zm = -d
    src_off: u32,     // start of the source mip in pyr (reduce)
    src_w: u32,
    src_h: u32,
    dst_off: u32,     // start of the written mip
    dst_w: u32,
    dst_h: u32,
    sky_zm: f32,      // march depth stored for sky
    sky_depth_test: f32,  // depth >= this (or not > 0) is sky
}

@group(0) @binding(0) var<uniform> p: Params;
@group(0) @binding(1) var<storage, read_write> pyr: array<f32>;
@group(0) @binding(2) var<storage, read> depth: array<f32>;

@compute @workgroup_size(16, 16)
fn march(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x >= p.dst_w || id.y >= p.dst_h) { return; }
    let d = depth[id.y * p.dst_w + id.x];
    var zm = p.sky_zm;
    if (d < p.sky_depth_test && d > 0.0) {
        zm = select(1.0 / d, -d, p.ortho != 0u);
    }
    pyr[id.y * p.stride + id.x] = zm;
}

@compute @workgroup_size(16, 16)
fn reduce(@builtin(global_invocation_id) id: vec3<u32>) {
    if (id.x >= p.dst_w || id.y >= p.dst_h) { return; }
    let y0 = 2u * id.y;
    let y1 = min(y0 + 1u, p.src_h - 1u);
    let x0 = 2u * id.x;
    let x1 = min(x0 + 1u, p.src_w - 1u);
    let r0 = p.src_off + y0 * p.stride;
    let r1 = p.src_off + y1 * p.stride;
    let a = max(pyr[r0 + x0], pyr[r0 + x1]);
    let b = max(pyr[r1 + x0], pyr[r1 + x1]);
    pyr[p.dst_off + id.y * p.stride + id.x] = max(a, b);
}
