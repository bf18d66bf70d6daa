// Indirect dispatch arguments (FFX PrepareIndirectArgs), after core/gpu/classify.wgsl.
// The intersect's dispatch size from the ray count: 64 rays a workgroup, at most 32768
// workgroups along x (the per-dimension limit is 65535).
@group(0) @binding(0) var<storage, read_write> count_in: array<u32, 4>;
@group(0) @binding(1) var<storage, read_write> args: array<u32, 4>;

@compute @workgroup_size(1)
fn indirect_args() {
    let n = count_in[0];
    let g = (n + 63u) / 64u;
    let gx = min(max(g, 1u), 32768u);
    args[0] = gx;
    args[1] = max((g + gx - 1u) / gx, 1u);
    args[2] = 1u;
    args[3] = n;
}
