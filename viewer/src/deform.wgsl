// The viewer's GPU synthesis of one frame (gpu_deform.rs): the same four steps as the core's
// CPU path, in f32 and in coordinates relative to the rest pose's bounding-box centre.
// Each pass is its own module (gpu_deform.rs cuts this file at the `//!` markers and puts
// the common part, and the normals for the passes that need them, before the pass), so
// that binding numbers are reused between the passes.

//! common
struct Params {
    // Vertices this pass writes.
    n: u32,
    // Blend-shape weights (the detail layer's training examples).
    n_examples: u32,
    pad0: u32,
    pad1: u32,
    // The rest bbox centre: added back to the positions the render reads.
    origin: vec4<f32>,
};
@group(0) @binding(0) var<uniform> params: Params;

//! normals
// (With the displace and shade passes, which declare POSITIONS, fan_offsets and fans.)
const FAN_START: u32 = 0x80000000u;

// The area-weighted normal of vertex `i` over its fans (normals::VertexNormalsOperator):
// the sum of (p_prev − p_i) × (p_e − p_i) over entries that do not start a fan, normalised;
// zero where the faces cancel out.
fn normal_of(i: u32) -> vec3<f32> {
    let p = POSITIONS[i].xyz;
    var s = vec3<f32>(0.0);
    var prev = vec3<f32>(0.0);
    let end = fan_offsets[i + 1u];
    for (var k = fan_offsets[i]; k < end; k++) {
        let e = fans[k];
        let d = POSITIONS[e & ~FAN_START].xyz - p;
        if ((e & FAN_START) == 0u) {
            s += cross(prev, d);
        }
        prev = d;
    }
    let l = length(s);
    if (l > 0.0) {
        return s / l;
    }
    return vec3<f32>(0.0);
}

//! skin
// Eq. (1): each vertex blends its bones' [R | t] rows (bone b: rows 3b, 3b+1, 3b+2) by its
// weights and applies the blend to its rest position (skinning_weights::LbsOperator).
@group(0) @binding(1) var<storage, read> rest: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> lbs_offsets: array<u32>;
// (bone, weight bits) per influence.
@group(0) @binding(3) var<storage, read> lbs_entries: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read> bones: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> skinned: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let stride = groups.x * 64u;
    for (var i = gid.x; i < params.n; i += stride) {
        var r0 = vec4<f32>(0.0);
        var r1 = vec4<f32>(0.0);
        var r2 = vec4<f32>(0.0);
        let end = lbs_offsets[i + 1u];
        for (var k = lbs_offsets[i]; k < end; k++) {
            let e = lbs_entries[k];
            let w = bitcast<f32>(e.y);
            let b = 3u * e.x;
            r0 += w * bones[b];
            r1 += w * bones[b + 1u];
            r2 += w * bones[b + 2u];
        }
        let p = vec4<f32>(rest[i].xyz, 1.0);
        skinned[i] = vec4<f32>(dot(r0, p), dot(r1, p), dot(r2, p), 0.0);
    }
}

//! subdivide
// Loop subdivision as the sparse fine_from_coarse operator (loop_subdivision::LoopSubdivision).
@group(0) @binding(1) var<storage, read> coarse: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> sub_offsets: array<u32>;
// (coarse vertex, weight bits) per stencil entry.
@group(0) @binding(3) var<storage, read> sub_entries: array<vec2<u32>>;
@group(0) @binding(4) var<storage, read_write> fine: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let stride = groups.x * 64u;
    for (var i = gid.x; i < params.n; i += stride) {
        var s = vec3<f32>(0.0);
        let end = sub_offsets[i + 1u];
        for (var k = sub_offsets[i]; k < end; k++) {
            let e = sub_entries[k];
            s += bitcast<f32>(e.y) * coarse[e.x].xyz;
        }
        fine[i] = vec4<f32>(s, 0.0);
    }
}

//! displace
// Eq. (4): each subdivided vertex moves along its normal by its displacement, the detail
// layer's blend shapes h_i = mean_i + Σ_f w_f target_f,i (detail_layer::blend_shape_basis),
// stored as the means (#V) followed by each target (#V).
@group(0) @binding(1) var<storage, read> POSITIONS: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> fan_offsets: array<u32>;
@group(0) @binding(3) var<storage, read> fans: array<u32>;
@group(0) @binding(4) var<storage, read> detail: array<f32>;
@group(0) @binding(5) var<storage, read> weights: array<f32>;
@group(0) @binding(6) var<storage, read_write> displaced: array<vec4<f32>>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let stride = groups.x * 64u;
    let f = params.n_examples;
    let n = params.n;
    for (var i = gid.x; i < n; i += stride) {
        // mean, then the targets, each over all vertices: neighbouring invocations read
        // neighbouring words
        var h = detail[i];
        for (var k = 0u; k < f; k++) {
            h += weights[k] * detail[(k + 1u) * n + i];
        }
        let p = POSITIONS[i].xyz;
        displaced[i] = vec4<f32>(p + h * normal_of(i), 0.0);
    }
}

//! shade
// The render's vertex buffer: world position and the area-weighted normal of the final mesh
// (what render.rs computes on the CPU path), 6 floats a vertex.
@group(0) @binding(1) var<storage, read> POSITIONS: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> fan_offsets: array<u32>;
@group(0) @binding(3) var<storage, read> fans: array<u32>;
@group(0) @binding(4) var<storage, read_write> vertex_out: array<f32>;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let stride = groups.x * 64u;
    for (var i = gid.x; i < params.n; i += stride) {
        let p = POSITIONS[i].xyz + params.origin.xyz;
        let n = normal_of(i);
        let o = 6u * i;
        vertex_out[o] = p.x;
        vertex_out[o + 1u] = p.y;
        vertex_out[o + 2u] = p.z;
        vertex_out[o + 3u] = n.x;
        vertex_out[o + 4u] = n.y;
        vertex_out[o + 5u] = n.z;
    }
}
