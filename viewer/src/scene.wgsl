// The 3D view: a Phong-shaded mesh, lines (wireframe, grid, skeleton) and screen-space dots.

struct Globals {
    clip_from_world: mat4x4<f32>,
    eye: vec4<f32>,
    // xy: viewport size in pixels
    viewport: vec4<f32>,
    // the wireframe colour
    wire: vec4<f32>,
};

@group(0) @binding(0) var<uniform> g: Globals;

struct MeshOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) color: vec3<f32>,
};

@vertex
fn vs_mesh(@location(0) pos: vec3<f32>, @location(1) nrm: vec3<f32>, @location(2) col: vec3<f32>) -> MeshOut {
    var out: MeshOut;
    out.clip = g.clip_from_world * vec4<f32>(pos, 1.0);
    out.world = pos;
    out.normal = nrm;
    out.color = col;
    return out;
}

@fragment
fn fs_mesh(in: MeshOut) -> @location(0) vec4<f32> {
    let v = normalize(g.eye.xyz - in.world);
    var n = normalize(in.normal);
    if (dot(n, v) < 0.0) {
        n = -n; // two-sided
    }
    // A key light above the camera's right shoulder and a dim fill from the left (Phong).
    let key = normalize(v + vec3<f32>(0.35, 0.6, 0.0));
    let fill = normalize(v + vec3<f32>(-0.6, -0.2, 0.0));
    let r = reflect(-key, n);
    let diffuse = 0.75 * max(dot(n, key), 0.0) + 0.25 * max(dot(n, fill), 0.0);
    let specular = 0.25 * pow(max(dot(r, v), 0.0), 32.0);
    let c = in.color * (0.15 + diffuse) + vec3<f32>(specular);
    return vec4<f32>(c, 1.0);
}

struct LineOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) color: vec3<f32>,
};

// Wireframe edges: the mesh's own vertex buffer, one colour, pulled towards the eye so they
// win the depth test against their own triangles.
@vertex
fn vs_wire(@location(0) pos: vec3<f32>) -> LineOut {
    var out: LineOut;
    out.clip = g.clip_from_world * vec4<f32>(pos, 1.0);
    out.clip.z = out.clip.z - 0.0004 * out.clip.w;
    out.color = g.wire.rgb;
    return out;
}

@vertex
fn vs_line(@location(0) pos: vec3<f32>, @location(1) col: vec3<f32>) -> LineOut {
    var out: LineOut;
    out.clip = g.clip_from_world * vec4<f32>(pos, 1.0);
    out.color = col;
    return out;
}

@fragment
fn fs_line(in: LineOut) -> @location(0) vec4<f32> {
    return vec4<f32>(in.color, 1.0);
}

struct DotOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) color: vec3<f32>,
    @location(1) corner: vec2<f32>,
};

// Dots: one instanced quad per point, `radius` pixels, drawn over the mesh.
@vertex
fn vs_dot(@builtin(vertex_index) vi: u32, @location(0) center: vec3<f32>, @location(1) col: vec3<f32>, @location(2) radius: f32) -> DotOut {
    var corners = array<vec2<f32>, 6>(vec2(-1.0, -1.0), vec2(1.0, -1.0), vec2(1.0, 1.0), vec2(-1.0, -1.0), vec2(1.0, 1.0), vec2(-1.0, 1.0));
    let c = corners[vi];
    var out: DotOut;
    out.clip = g.clip_from_world * vec4<f32>(center, 1.0);
    out.clip = vec4<f32>(out.clip.xy + c * radius * 2.0 / g.viewport.xy * out.clip.w, out.clip.zw);
    out.color = col;
    out.corner = c;
    return out;
}

@fragment
fn fs_dot(in: DotOut) -> @location(0) vec4<f32> {
    let r = length(in.corner);
    if (r > 1.0) {
        discard;
    }
    // a dark rim so dots read on any background
    let rim = select(1.0, 0.25, r > 0.72);
    return vec4<f32>(in.color * rim, 1.0);
}
