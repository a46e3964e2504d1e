//! The 3D view on wgpu: draws a [`Scene`] (mesh, wireframe, grid, skeleton, dots) into an
//! offscreen texture that the window shows as an egui image and the headless mode reads back.

use bytemuck::{Pod, Zeroable};
use sparsedeform::normals::{vertex_normals_of, NormalWeighting};
use sparsedeform::Vec3;
use wgpu::util::DeviceExt;

use crate::camera::Camera;

/// The offscreen colour format: sRGB, what egui samples and what a PNG stores.
pub const COLOR_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8UnormSrgb;
const DEPTH_FORMAT: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const BACKGROUND: wgpu::Color = wgpu::Color { r: 0.045, g: 0.05, b: 0.06, a: 1.0 };

/// The MSAA samples for an adapter: 4 on a GPU, 1 on a software rasteriser (lavapipe), where
/// multisampling costs more than the rest of the frame.
pub fn default_samples(info: &wgpu::AdapterInfo) -> u32 {
    if info.device_type == wgpu::DeviceType::Cpu { 1 } else { 4 }
}

/// A dot drawn over the mesh: a control point, end effector or joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dot {
    pub position: Vec3,
    /// Linear RGB.
    pub color: [f32; 3],
    /// Radius in pixels.
    pub radius: f32,
}

/// Everything one frame of the 3D view shows.
pub struct Scene<'a> {
    pub camera: &'a Camera,
    /// #V posed vertices, in the faces' indexing given to [`SceneRenderer::set_mesh`]; None:
    /// the vertex buffer ([`SceneRenderer::vertex_buffer`]) already holds this frame's
    /// positions and normals (the GPU path, `gpu_deform.rs`).
    pub vertices: Option<&'a [Vec3]>,
    pub wireframe: bool,
    pub grid: bool,
    /// Line segments (skeleton bones), each with a linear RGB colour, drawn over the mesh.
    pub segments: &'a [(Vec3, Vec3, [f32; 3])],
    pub dots: &'a [Dot],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct Globals {
    clip_from_world: [[f32; 4]; 4],
    eye: [f32; 4],
    viewport: [f32; 4],
    wire: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct LineVertex {
    position: [f32; 3],
    color: [f32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct DotInstance {
    center: [f32; 3],
    color: [f32; 3],
    radius: f32,
}

/// The render targets at one size: multisampled colour and depth, resolved into `output`.
struct Targets {
    size: [u32; 2],
    /// The multisampled colour target; `None` at one sample (drawn into `output` directly).
    msaa: Option<wgpu::TextureView>,
    depth: wgpu::TextureView,
    output: wgpu::Texture,
    output_view: wgpu::TextureView,
    /// `output` seen as Rgba8Unorm (the encoded bytes), the view egui shows.
    egui_view: wgpu::TextureView,
}

/// The mesh on the GPU: positions and normals rewritten every frame (uploaded, or written by
/// the GPU path's compute shaders), colours on demand.
struct MeshBuffers {
    n_vertices: usize,
    faces: Vec<[usize; 3]>,
    dynamic: wgpu::Buffer,
    colors: wgpu::Buffer,
    triangles: wgpu::Buffer,
    n_triangle_indices: u32,
    edges: wgpu::Buffer,
    n_edge_indices: u32,
    grid: wgpu::Buffer,
    n_grid_vertices: u32,
}

/// Pipelines, uniforms and buffers of the 3D view.
pub struct SceneRenderer {
    samples: u32,
    globals: wgpu::Buffer,
    bind_group: wgpu::BindGroup,
    mesh_pipeline: wgpu::RenderPipeline,
    wire_pipeline: wgpu::RenderPipeline,
    line_pipeline: wgpu::RenderPipeline,
    overlay_pipeline: wgpu::RenderPipeline,
    dot_pipeline: wgpu::RenderPipeline,
    mesh: Option<MeshBuffers>,
    targets: Option<Targets>,
    /// Scratch for the interleaved position/normal upload, #V × 6.
    staging: Vec<f32>,
}

fn vertex_layout(stride: usize, attributes: &[wgpu::VertexAttribute], step: wgpu::VertexStepMode) -> wgpu::VertexBufferLayout<'_> {
    wgpu::VertexBufferLayout { array_stride: stride as u64, step_mode: step, attributes }
}

impl SceneRenderer {
    /// Compiles the shaders and builds the pipelines for `samples` MSAA samples (1 or 4).
    pub fn new(device: &wgpu::Device, samples: u32) -> SceneRenderer {
        assert!(samples == 1 || samples == 4, "1 or 4 samples (all adapters support both)");
        let shader = device.create_shader_module(wgpu::include_wgsl!("scene.wgsl"));
        let globals = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("globals"),
            size: std::mem::size_of::<Globals>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("globals"),
            entries: &[wgpu::BindGroupLayoutEntry {
                binding: 0,
                visibility: wgpu::ShaderStages::VERTEX_FRAGMENT,
                ty: wgpu::BindingType::Buffer { ty: wgpu::BufferBindingType::Uniform, has_dynamic_offset: false, min_binding_size: None },
                count: None,
            }],
        });
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("globals"),
            layout: &layout,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: globals.as_entire_binding() }],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor { label: None, bind_group_layouts: &[&layout], push_constant_ranges: &[] });

        let pos_normal = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3];
        let color = wgpu::vertex_attr_array![2 => Float32x3];
        let pos_only = wgpu::vertex_attr_array![0 => Float32x3];
        let pos_color = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3];
        let dot = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32];
        let vertex = wgpu::VertexStepMode::Vertex;

        let pipeline = |label: &str, vs: &str, fs: &str, buffers: &[wgpu::VertexBufferLayout], topology: wgpu::PrimitiveTopology, depth: (bool, wgpu::CompareFunction)| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(&pipeline_layout),
                vertex: wgpu::VertexState { module: &shader, entry_point: Some(vs), compilation_options: Default::default(), buffers },
                primitive: wgpu::PrimitiveState { topology, cull_mode: None, ..Default::default() },
                depth_stencil: Some(wgpu::DepthStencilState {
                    format: DEPTH_FORMAT,
                    depth_write_enabled: depth.0,
                    depth_compare: depth.1,
                    stencil: Default::default(),
                    bias: Default::default(),
                }),
                multisample: wgpu::MultisampleState { count: samples, ..Default::default() },
                fragment: Some(wgpu::FragmentState {
                    module: &shader,
                    entry_point: Some(fs),
                    compilation_options: Default::default(),
                    targets: &[Some(COLOR_FORMAT.into())],
                }),
                multiview: None,
                cache: None,
            })
        };
        let less = (true, wgpu::CompareFunction::LessEqual);
        let mesh_pipeline = pipeline(
            "mesh",
            "vs_mesh",
            "fs_mesh",
            &[vertex_layout(24, &pos_normal, vertex), vertex_layout(12, &color, vertex)],
            wgpu::PrimitiveTopology::TriangleList,
            less,
        );
        let wire_pipeline = pipeline("wire", "vs_wire", "fs_line", &[vertex_layout(24, &pos_only, vertex)], wgpu::PrimitiveTopology::LineList, less);
        let line_pipeline = pipeline("lines", "vs_line", "fs_line", &[vertex_layout(24, &pos_color, vertex)], wgpu::PrimitiveTopology::LineList, less);
        // Skeleton lines run inside the mesh: drawn over it.
        let overlay_pipeline =
            pipeline("overlay lines", "vs_line", "fs_line", &[vertex_layout(24, &pos_color, vertex)], wgpu::PrimitiveTopology::LineList, (false, wgpu::CompareFunction::Always));
        let dot_pipeline = pipeline(
            "dots",
            "vs_dot",
            "fs_dot",
            &[vertex_layout(28, &dot, wgpu::VertexStepMode::Instance)],
            wgpu::PrimitiveTopology::TriangleList,
            (false, wgpu::CompareFunction::Always),
        );
        SceneRenderer { samples, globals, bind_group, mesh_pipeline, wire_pipeline, line_pipeline, overlay_pipeline, dot_pipeline, mesh: None, targets: None, staging: Vec::new() }
    }

    /// Uploads a new mesh topology: `faces` (#T) over `n` vertices; `rest` (any points of the
    /// mesh) places the ground grid under it (+y up).
    pub fn set_mesh(&mut self, device: &wgpu::Device, n: usize, rest: &[Vec3], faces: &[[usize; 3]], colors: &[[f32; 3]]) {
        let triangles: Vec<u32> = faces.iter().flatten().map(|&i| i as u32).collect();
        let mut edges: Vec<(u32, u32)> = faces.iter().flat_map(|f| [(f[0], f[1]), (f[1], f[2]), (f[2], f[0])]).map(|(a, b)| (a.min(b) as u32, a.max(b) as u32)).collect();
        edges.sort_unstable();
        edges.dedup();
        let edges: Vec<u32> = edges.into_iter().flat_map(|(a, b)| [a, b]).collect();
        let grid = grid_lines(rest);
        let init = |label: &str, contents: &[u8], usage: wgpu::BufferUsages| device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents, usage });
        let vertex = wgpu::BufferUsages::VERTEX | wgpu::BufferUsages::COPY_DST;
        // Also written by the GPU path's compute shaders, and read back by the tests.
        let dynamic_usage = vertex | wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC;
        self.mesh = Some(MeshBuffers {
            n_vertices: n,
            faces: faces.to_vec(),
            dynamic: device.create_buffer(&wgpu::BufferDescriptor { label: Some("positions"), size: (n * 24).max(24) as u64, usage: dynamic_usage, mapped_at_creation: false }),
            colors: init("colors", bytemuck::cast_slice(colors), vertex),
            triangles: init("triangles", bytemuck::cast_slice(&triangles), wgpu::BufferUsages::INDEX),
            n_triangle_indices: triangles.len() as u32,
            edges: init("edges", bytemuck::cast_slice(&edges), wgpu::BufferUsages::INDEX),
            n_edge_indices: edges.len() as u32,
            grid: init("grid", bytemuck::cast_slice(&grid), wgpu::BufferUsages::VERTEX),
            n_grid_vertices: grid.len() as u32,
        });
    }

    /// Vertices of the mesh uploaded by [`Self::set_mesh`] (0 before).
    pub fn n_vertices(&self) -> usize {
        self.mesh.as_ref().map_or(0, |m| m.n_vertices)
    }

    /// The mesh's vertex buffer: #V `(position, normal)` rows of 6 `f32`.
    pub fn vertex_buffer(&self) -> Option<&wgpu::Buffer> {
        self.mesh.as_ref().map(|m| &m.dynamic)
    }

    /// The vertex buffer read back (positions and normals, #V); blocks.
    pub fn read_vertices(&self, device: &wgpu::Device, queue: &wgpu::Queue) -> Option<Vec<[f32; 6]>> {
        let mesh = self.mesh.as_ref()?;
        let bytes = read_buffer(device, queue, &mesh.dynamic, 24 * mesh.n_vertices as u64)?;
        Some(bytemuck::cast_slice::<u8, [f32; 6]>(&bytes).to_vec())
    }

    /// Replaces the per-vertex colours (#V, linear RGB).
    pub fn set_colors(&mut self, queue: &wgpu::Queue, colors: &[[f32; 3]]) {
        if let Some(mesh) = &self.mesh {
            assert_eq!(colors.len(), mesh.n_vertices, "one colour per vertex");
            queue.write_buffer(&mesh.colors, 0, bytemuck::cast_slice(colors));
        }
    }

    /// The texture the last [`Self::render`] drew into (sRGB), as the Rgba8Unorm view egui
    /// expects (it blends sRGB-encoded values).
    pub fn egui_view(&self) -> Option<&wgpu::TextureView> {
        self.targets.as_ref().map(|t| &t.egui_view)
    }

    /// Whether the next render at `size` makes new targets (so a new texture to register).
    pub fn needs_resize(&self, size: [u32; 2]) -> bool {
        self.targets.as_ref().is_none_or(|t| t.size != size)
    }

    fn ensure_targets(&mut self, device: &wgpu::Device, size: [u32; 2]) {
        if !self.needs_resize(size) {
            return;
        }
        let extent = wgpu::Extent3d { width: size[0], height: size[1], depth_or_array_layers: 1 };
        let texture = |label: &str, format: wgpu::TextureFormat, samples: u32, usage: wgpu::TextureUsages| {
            device.create_texture(&wgpu::TextureDescriptor {
                label: Some(label),
                size: extent,
                mip_level_count: 1,
                sample_count: samples,
                dimension: wgpu::TextureDimension::D2,
                format,
                usage,
                // egui samples its textures as Rgba8Unorm holding sRGB-encoded bytes
                view_formats: if format == COLOR_FORMAT { &[wgpu::TextureFormat::Rgba8Unorm] } else { &[] },
            })
        };
        let attachment = wgpu::TextureUsages::RENDER_ATTACHMENT;
        let output = texture("scene", COLOR_FORMAT, 1, attachment | wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_SRC);
        self.targets = Some(Targets {
            size,
            msaa: (self.samples > 1).then(|| texture("scene msaa", COLOR_FORMAT, self.samples, attachment).create_view(&Default::default())),
            depth: texture("scene depth", DEPTH_FORMAT, self.samples, attachment).create_view(&Default::default()),
            output_view: output.create_view(&Default::default()),
            egui_view: output.create_view(&wgpu::TextureViewDescriptor { format: Some(wgpu::TextureFormat::Rgba8Unorm), ..Default::default() }),
            output,
        });
    }

    /// Draws `scene` at `size` pixels into [`Self::output`] (submitted, not waited for).
    pub fn render(&mut self, device: &wgpu::Device, queue: &wgpu::Queue, size: [u32; 2], scene: &Scene) {
        let size = [size[0].max(1), size[1].max(1)];
        self.ensure_targets(device, size);
        let sizef = [size[0] as f32, size[1] as f32];
        let eye = scene.camera.eye();
        let globals = Globals {
            clip_from_world: scene.camera.clip_from_world(sizef).into(),
            eye: [eye.x, eye.y, eye.z, 1.0],
            viewport: [sizef[0], sizef[1], 0.0, 0.0],
            wire: [0.02, 0.02, 0.025, 1.0],
        };
        queue.write_buffer(&self.globals, 0, bytemuck::bytes_of(&globals));
        if let (Some(mesh), Some(vertices)) = (&self.mesh, scene.vertices) {
            assert_eq!(vertices.len(), mesh.n_vertices, "the scene's vertices match the uploaded mesh");
            let normals = vertex_normals_of(vertices, &mesh.faces, NormalWeighting::Area);
            self.staging.clear();
            for (p, n) in vertices.iter().zip(&normals) {
                self.staging.extend([p[0] as f32, p[1] as f32, p[2] as f32, n[0] as f32, n[1] as f32, n[2] as f32]);
            }
            queue.write_buffer(&mesh.dynamic, 0, bytemuck::cast_slice(&self.staging));
        }
        let lines: Vec<LineVertex> = scene
            .segments
            .iter()
            .flat_map(|(a, b, c)| [LineVertex { position: a.map(|x| x as f32), color: *c }, LineVertex { position: b.map(|x| x as f32), color: *c }])
            .collect();
        let dots: Vec<DotInstance> = scene.dots.iter().map(|d| DotInstance { center: d.position.map(|x| x as f32), color: d.color, radius: d.radius }).collect();
        let init = |contents: &[u8]| device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: None, contents, usage: wgpu::BufferUsages::VERTEX });
        let line_buffer = (!lines.is_empty()).then(|| init(bytemuck::cast_slice(&lines)));
        let dot_buffer = (!dots.is_empty()).then(|| init(bytemuck::cast_slice(&dots)));

        let targets = self.targets.as_ref().expect("targets were just made");
        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("scene") });
        {
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("scene"),
                color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                    view: targets.msaa.as_ref().unwrap_or(&targets.output_view),
                    resolve_target: targets.msaa.as_ref().map(|_| &targets.output_view),
                    ops: wgpu::Operations {
                        load: wgpu::LoadOp::Clear(BACKGROUND),
                        store: if targets.msaa.is_some() { wgpu::StoreOp::Discard } else { wgpu::StoreOp::Store },
                    },
                })],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &targets.depth,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Discard }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
            });
            pass.set_bind_group(0, &self.bind_group, &[]);
            if let Some(mesh) = &self.mesh {
                if scene.grid && mesh.n_grid_vertices > 0 {
                    pass.set_pipeline(&self.line_pipeline);
                    pass.set_vertex_buffer(0, mesh.grid.slice(..));
                    pass.draw(0..mesh.n_grid_vertices, 0..1);
                }
                pass.set_pipeline(&self.mesh_pipeline);
                pass.set_vertex_buffer(0, mesh.dynamic.slice(..));
                pass.set_vertex_buffer(1, mesh.colors.slice(..));
                pass.set_index_buffer(mesh.triangles.slice(..), wgpu::IndexFormat::Uint32);
                pass.draw_indexed(0..mesh.n_triangle_indices, 0, 0..1);
                if scene.wireframe {
                    pass.set_pipeline(&self.wire_pipeline);
                    pass.set_vertex_buffer(0, mesh.dynamic.slice(..));
                    pass.set_index_buffer(mesh.edges.slice(..), wgpu::IndexFormat::Uint32);
                    pass.draw_indexed(0..mesh.n_edge_indices, 0, 0..1);
                }
            }
            if let Some(buffer) = &line_buffer {
                pass.set_pipeline(&self.overlay_pipeline);
                pass.set_vertex_buffer(0, buffer.slice(..));
                pass.draw(0..lines.len() as u32, 0..1);
            }
            if let Some(buffer) = &dot_buffer {
                pass.set_pipeline(&self.dot_pipeline);
                pass.set_vertex_buffer(0, buffer.slice(..));
                pass.draw(0..6, 0..dots.len() as u32);
            }
        }
        queue.submit([encoder.finish()]);
    }

    /// Reads [`Self::output`] back: `size[0] × size[1]` RGBA8 (sRGB) rows, top first. Blocks.
    pub fn read_output(&self, device: &wgpu::Device, queue: &wgpu::Queue) -> Option<([u32; 2], Vec<u8>)> {
        let targets = self.targets.as_ref()?;
        let [w, h] = targets.size;
        let row = (w * 4).div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT;
        let buffer = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("readback"),
            size: (row * h) as u64,
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        let mut encoder = device.create_command_encoder(&Default::default());
        encoder.copy_texture_to_buffer(
            targets.output.as_image_copy(),
            wgpu::TexelCopyBufferInfo { buffer: &buffer, layout: wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(row), rows_per_image: Some(h) } },
            wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
        );
        queue.submit([encoder.finish()]);
        if !map_read(device, &buffer) {
            return None;
        }
        let data = buffer.slice(..).get_mapped_range();
        let mut out = Vec::with_capacity((w * h * 4) as usize);
        for y in 0..h as usize {
            out.extend_from_slice(&data[y * row as usize..][..(w * 4) as usize]);
        }
        drop(data);
        buffer.unmap();
        Some(([w, h], out))
    }
}

/// A ground grid under the box of `rest` (+y up): 21 lines each way over 1.6× its largest
/// horizontal side, the x axis red and the z axis blue.
fn grid_lines(rest: &[Vec3]) -> Vec<LineVertex> {
    if rest.is_empty() {
        return Vec::new();
    }
    let (lo, hi) = bounds(rest);
    let centre = [(lo[0] + hi[0]) * 0.5, (lo[2] + hi[2]) * 0.5];
    let half = 0.8 * (hi[0] - lo[0]).max(hi[2] - lo[2]).max(1e-6);
    let y = lo[1] as f32;
    let n = 10;
    let step = half / n as f64;
    let mut out = Vec::new();
    for i in -n..=n {
        let t = i as f64 * step;
        let (cx, cz) = (if i == 0 { [0.55, 0.15, 0.15] } else { [0.16, 0.17, 0.19] }, if i == 0 { [0.15, 0.2, 0.6] } else { [0.16, 0.17, 0.19] });
        let x = (centre[0] + t) as f32;
        let z = (centre[1] + t) as f32;
        let (x0, x1) = ((centre[0] - half) as f32, (centre[0] + half) as f32);
        let (z0, z1) = ((centre[1] - half) as f32, (centre[1] + half) as f32);
        out.push(LineVertex { position: [x0, y, z], color: cx });
        out.push(LineVertex { position: [x1, y, z], color: cx });
        out.push(LineVertex { position: [x, y, z0], color: cz });
        out.push(LineVertex { position: [x, y, z1], color: cz });
    }
    out
}

/// Axis-aligned bounds (lo, hi) of a non-empty point set.
pub fn bounds(points: &[Vec3]) -> (Vec3, Vec3) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        for d in 0..3 {
            lo[d] = lo[d].min(p[d]);
            hi[d] = hi[d].max(p[d]);
        }
    }
    (lo, hi)
}

/// The first `size` bytes of `buffer` (which has `COPY_SRC`), read back; blocks.
pub fn read_buffer(device: &wgpu::Device, queue: &wgpu::Queue, buffer: &wgpu::Buffer, size: u64) -> Option<Vec<u8>> {
    let size = size.div_ceil(wgpu::COPY_BUFFER_ALIGNMENT) * wgpu::COPY_BUFFER_ALIGNMENT;
    let staging = device.create_buffer(&wgpu::BufferDescriptor { label: Some("readback"), size: size.max(4), usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ, mapped_at_creation: false });
    let mut encoder = device.create_command_encoder(&Default::default());
    encoder.copy_buffer_to_buffer(buffer, 0, &staging, 0, size);
    queue.submit([encoder.finish()]);
    if !map_read(device, &staging) {
        return None;
    }
    let out = staging.slice(..).get_mapped_range().to_vec();
    staging.unmap();
    Some(out)
}

/// Maps all of `buffer` (which has `MAP_READ`) for reading and waits for it; whether it is
/// mapped. On false the caller must still `unmap` a buffer it keeps (a pending map would
/// fail its next use).
pub fn map_read(device: &wgpu::Device, buffer: &wgpu::Buffer) -> bool {
    let (tx, rx) = std::sync::mpsc::channel();
    buffer.slice(..).map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    device.poll(wgpu::PollType::Wait).is_ok() && matches!(rx.recv(), Ok(Ok(())))
}
