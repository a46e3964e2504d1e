//! The GPU path of the synthesis: skinning (Eq. 1), Loop subdivision, the detail layer's
//! blend-shape displacement along the normals (Eq. 4) and the final normals, in wgpu compute
//! shaders (`deform.wgsl`) over buffers uploaded once per model.
//!
//! A frame uploads only its [`RigFrame`]: every bone's `pose_from_rest` (48 bytes a bone) and
//! the detail layer's per-frame weights (4 bytes a training example), the representation the
//! glTF/USD exporters write, so the GPU, the exporters and the CPU synthesis apply the same
//! numbers. The CPU still predicts the frame (rotations and the Poisson translations, §7);
//! the GPU applies it. The arithmetic is the core's (`LbsOperator`, `LoopSubdivision`,
//! `VertexNormalsOperator`, `DetailLayer::blend_shape_basis`), in `f32` and relative to the
//! rest pose's bounding-box centre, so that rounding is relative to the mesh's size wherever
//! it sits (the comparison with the CPU path is a test: within 1e-5 of the bbox).

use sparsedeform::detail_layer::DetailMode;
use sparsedeform::model::Model;
use sparsedeform::normals::VertexNormalsOperator;
use sparsedeform::rig_frame::RigFrame;
use wgpu::util::DeviceExt;

const SHADERS: &str = include_str!("deform.wgsl");
/// Storage buffers the displacement pass binds (the most of any pass).
const STORAGE_BUFFERS_NEEDED: u32 = 6;
const WORKGROUP: usize = 64;

/// The pass `name` of `deform.wgsl`, with the common part and, where asked, the normals.
fn module_source(name: &str, with_normals: bool) -> String {
    let section = |s: &str| -> &str {
        let marker = format!("//! {s}\n");
        let start = SHADERS.find(&marker).unwrap_or_else(|| panic!("deform.wgsl has no section {s}")) + marker.len();
        let end = SHADERS[start..].find("//! ").map_or(SHADERS.len(), |e| start + e);
        &SHADERS[start..end]
    };
    let mut out = section("common").to_string();
    if with_normals {
        out += section("normals");
    }
    out + section(name)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    n: u32,
    n_examples: u32,
    pad: [u32; 2],
    origin: [f32; 4],
}

/// Timestamps around the compute pass, where the device has them.
struct Timer {
    queries: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    readback: wgpu::Buffer,
    period_ns: f32,
}

/// The detail layer's buffers and passes.
struct DetailPasses {
    n_fine: usize,
    n_examples: usize,
    weights: wgpu::Buffer,
    subdivide: wgpu::BindGroup,
    displace: wgpu::BindGroup,
    shade_params: wgpu::Buffer,
    displaced: wgpu::Buffer,
    fans: (wgpu::Buffer, wgpu::Buffer),
}

/// A model's synthesis on the GPU.
pub struct GpuDeformer {
    /// The rest bbox centre, the origin of the GPU's coordinates.
    origin: [f64; 3],
    n_base: usize,
    n_bones: usize,
    bones: wgpu::Buffer,
    skin: wgpu::BindGroup,
    skinned: wgpu::Buffer,
    base_fans: (wgpu::Buffer, wgpu::Buffer),
    base_shade_params: wgpu::Buffer,
    detail: Option<DetailPasses>,
    pipelines: [wgpu::ComputePipeline; 4],
    timer: Option<Timer>,
    /// Bytes the last frame uploaded.
    pub last_upload_bytes: usize,
    bone_rows: Vec<[f32; 4]>,
}

/// Why `device` cannot run the GPU path (None: it can).
pub fn unsupported(device: &wgpu::Device) -> Option<String> {
    let limits = device.limits();
    if limits.max_compute_workgroups_per_dimension == 0 || limits.max_compute_invocations_per_workgroup < WORKGROUP as u32 {
        return Some("the graphics device has no compute shaders".into());
    }
    if limits.max_storage_buffers_per_shader_stage < STORAGE_BUFFERS_NEEDED {
        return Some(format!("the graphics device binds {} storage buffers per shader, the GPU path needs {STORAGE_BUFFERS_NEEDED}", limits.max_storage_buffers_per_shader_stage));
    }
    None
}

fn entries_of(index: &[u32], weight: &[f64]) -> Vec<[u32; 2]> {
    index.iter().zip(weight).map(|(&i, &w)| [i, (w as f32).to_bits()]).collect()
}

impl GpuDeformer {
    /// Uploads `model`'s rest pose, skinning weights, normals fans and (with a detail layer)
    /// subdivision stencils and blend shapes of the predicted detail mode. Errors for models
    /// without bones, or when a buffer exceeds what the device binds.
    pub fn new(device: &wgpu::Device, queue: &wgpu::Queue, model: &Model) -> Result<GpuDeformer, String> {
        if let Some(why) = unsupported(device) {
            return Err(why);
        }
        // Whatever wgpu refuses (a shader the driver cannot compile, a buffer it cannot make)
        // turns the GPU path off with a reason instead of the default handler's panic.
        device.push_error_scope(wgpu::ErrorFilter::Validation);
        device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let made = Self::make(device, queue, model);
        let out_of_memory = pollster::block_on(device.pop_error_scope());
        let invalid = pollster::block_on(device.pop_error_scope());
        match (made, invalid.or(out_of_memory)) {
            (Ok(g), None) => Ok(g),
            (Err(e), _) => Err(e),
            (Ok(_), Some(e)) => Err(format!("the graphics device refused the GPU path ({e})")),
        }
    }

    fn make(device: &wgpu::Device, queue: &wgpu::Queue, model: &Model) -> Result<GpuDeformer, String> {
        let lbs = model.lbs_operator().ok_or_else(|| format!("the {} method has no bones to skin on the GPU", model.method().name()))?;
        let rest = model.rest();
        let (lo, hi) = crate::render::bounds(rest);
        let origin = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 0.5 * (lo[2] + hi[2])];
        let limits = device.limits();
        let max_binding = (limits.max_storage_buffer_binding_size as u64).min(limits.max_buffer_size) as usize;
        // The per-vertex buffers the passes write (16 bytes a vertex) and the render's vertex
        // buffer the shade pass writes whole (24 bytes a vertex) must be bindable too.
        let largest = rest.len().max(model.details().map_or(0, |d| d.n_detailed()));
        if 24 * largest > max_binding {
            return Err(format!("{largest} vertices exceed the {} MB the graphics device binds", max_binding >> 20));
        }
        let storage = |label: &str, bytes: &[u8]| -> Result<wgpu::Buffer, String> {
            if bytes.len() > max_binding {
                return Err(format!("the model's {label} ({} MB) exceed the {} MB the graphics device binds", bytes.len() >> 20, max_binding >> 20));
            }
            // wgpu refuses empty bindings; a 16-byte stand-in is never read
            let padded;
            let contents = if bytes.is_empty() {
                padded = [0u8; 16];
                &padded[..]
            } else {
                bytes
            };
            Ok(device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some(label), contents, usage: wgpu::BufferUsages::STORAGE }))
        };
        let scratch = |label: &str, n: usize| device.create_buffer(&wgpu::BufferDescriptor { label: Some(label), size: (16 * n).max(16) as u64, usage: wgpu::BufferUsages::STORAGE, mapped_at_creation: false });
        let params = |n: usize, n_examples: usize| {
            let p = Params { n: n as u32, n_examples: n_examples as u32, pad: [0; 2], origin: [origin[0] as f32, origin[1] as f32, origin[2] as f32, 0.0] };
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor { label: Some("deform params"), contents: bytemuck::bytes_of(&p), usage: wgpu::BufferUsages::UNIFORM })
        };
        let local: Vec<[f32; 4]> = rest.iter().map(|p| [(p[0] - origin[0]) as f32, (p[1] - origin[1]) as f32, (p[2] - origin[2]) as f32, 0.0]).collect();
        let fans_of = |op: &VertexNormalsOperator, label: &str| -> Result<(wgpu::Buffer, wgpu::Buffer), String> {
            let (offsets, fans) = op.fans();
            Ok((storage(label, bytemuck::cast_slice(offsets))?, storage(label, bytemuck::cast_slice(fans))?))
        };

        let pipeline = |name: &str, normals: bool| {
            let module = device.create_shader_module(wgpu::ShaderModuleDescriptor { label: Some(name), source: wgpu::ShaderSource::Wgsl(module_source(name, normals).into()) });
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(name),
                layout: None,
                module: &module,
                entry_point: Some("main"),
                compilation_options: Default::default(),
                cache: None,
            })
        };
        let pipelines = [pipeline("skin", false), pipeline("subdivide", false), pipeline("displace", true), pipeline("shade", true)];
        let group = |pipeline: &wgpu::ComputePipeline, buffers: &[&wgpu::Buffer]| {
            let entries: Vec<wgpu::BindGroupEntry> = buffers.iter().enumerate().map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() }).collect();
            device.create_bind_group(&wgpu::BindGroupDescriptor { label: None, layout: &pipeline.get_bind_group_layout(0), entries: &entries })
        };

        let n_base = rest.len();
        let n_bones = lbs.n_bones();
        let (offsets, bone, weight) = lbs.csr();
        let rest_buffer = storage("rest", bytemuck::cast_slice(&local))?;
        let lbs_offsets = storage("skinning offsets", bytemuck::cast_slice(offsets))?;
        let lbs_entries = storage("skinning weights", bytemuck::cast_slice(&entries_of(bone, weight)))?;
        if 48 * n_bones > max_binding {
            return Err(format!("{n_bones} bones exceed what the graphics device binds"));
        }
        let bones = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("bones"),
            size: (48 * n_bones).max(16) as u64,
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let skinned = scratch("skinned", n_base);
        let skin_params = params(n_base, 0);
        let skin = group(&pipelines[0], &[&skin_params, &rest_buffer, &lbs_offsets, &lbs_entries, &bones, &skinned]);
        let base_op = VertexNormalsOperator::new(model.faces(), n_base).map_err(|e| format!("base normals: {e}"))?;
        let base_fans = fans_of(&base_op, "base fans")?;

        let detail = match model.details() {
            None => None,
            Some(layer) => {
                let n_fine = layer.n_detailed();
                let n_examples = layer.n_examples();
                let (offsets, columns, w) = layer.subdivision().csr();
                let sub_offsets = storage("subdivision offsets", bytemuck::cast_slice(offsets))?;
                let sub_entries = storage("subdivision stencils", bytemuck::cast_slice(&entries_of(columns, w)))?;
                let fine = scratch("subdivided", n_fine);
                let displaced = scratch("displaced", n_fine);
                let (mean, targets) = layer.blend_shape_basis(DetailMode::Predicted);
                // the means, then target after target (the shader's invocations, one a
                // vertex, read neighbouring words)
                let rows: Vec<f32> = mean.iter().chain(&targets).map(|&x| x as f32).collect();
                let detail_buffer = storage("blend shapes", bytemuck::cast_slice(&rows))?;
                let weights = device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("blend-shape weights"),
                    size: (4 * n_examples).max(16) as u64,
                    usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                let fans = fans_of(layer.normals_operator(), "detailed fans")?;
                let sub_params = params(n_fine, 0);
                let displace_params = params(n_fine, n_examples);
                let subdivide = group(&pipelines[1], &[&sub_params, &skinned, &sub_offsets, &sub_entries, &fine]);
                let displace = group(&pipelines[2], &[&displace_params, &fine, &fans.0, &fans.1, &detail_buffer, &weights, &displaced]);
                Some(DetailPasses { n_fine, n_examples, weights, subdivide, displace, shade_params: params(n_fine, 0), displaced, fans })
            }
        };
        let timer = device.features().contains(wgpu::Features::TIMESTAMP_QUERY).then(|| Timer {
            queries: device.create_query_set(&wgpu::QuerySetDescriptor { label: Some("deform time"), ty: wgpu::QueryType::Timestamp, count: 2 }),
            resolve: device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("deform time"),
                size: 16,
                usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                mapped_at_creation: false,
            }),
            readback: device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("deform time"),
                size: 16,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }),
            period_ns: queue.get_timestamp_period(),
        });
        Ok(GpuDeformer {
            origin,
            n_base,
            n_bones,
            bones,
            skin,
            skinned,
            base_fans,
            base_shade_params: params(n_base, 0),
            detail,
            pipelines,
            timer,
            last_upload_bytes: 0,
            bone_rows: Vec::with_capacity(3 * n_bones),
        })
    }

    /// Whether the model's detail layer is on the GPU.
    pub fn has_details(&self) -> bool {
        self.detail.is_some()
    }

    /// The vertices a frame writes: the detailed mesh's or the base's.
    pub fn n_vertices(&self, detailed: bool) -> usize {
        match (&self.detail, detailed) {
            (Some(d), true) => d.n_fine,
            _ => self.n_base,
        }
    }

    /// Uploads `frame` and synthesises it into `vertex_out` (the render's vertex buffer of
    /// [`Self::n_vertices`] `(position, normal)` rows of 6 `f32`): the detailed mesh when
    /// `detailed` (the frame must carry the predicted mode's detail weights), else the base.
    /// Submitted, not waited for.
    pub fn run(&mut self, device: &wgpu::Device, queue: &wgpu::Queue, frame: &RigFrame, detailed: bool, vertex_out: &wgpu::Buffer) -> Result<(), String> {
        if frame.pose_from_rest.len() != self.n_bones {
            return Err(format!("the rig frame has {} bones, the model {}", frame.pose_from_rest.len(), self.n_bones));
        }
        let detailed = detailed && self.detail.is_some();
        let n = self.n_vertices(detailed);
        if vertex_out.size() < (24 * n) as u64 {
            return Err(format!("the vertex buffer holds fewer than {n} vertices"));
        }
        // Each bone in the GPU's coordinates (origin c): y − c = R (x − c) + (R c + t − c).
        let c = nalgebra::Vector3::new(self.origin[0], self.origin[1], self.origin[2]);
        self.bone_rows.clear();
        for b in &frame.pose_from_rest {
            let r = b.rotation * b.scale;
            let t = r * c + b.translation - c;
            for row in 0..3 {
                self.bone_rows.push([r[(row, 0)] as f32, r[(row, 1)] as f32, r[(row, 2)] as f32, t[row] as f32]);
            }
        }
        queue.write_buffer(&self.bones, 0, bytemuck::cast_slice(&self.bone_rows));
        let mut upload = 16 * self.bone_rows.len();
        if detailed {
            let d = self.detail.as_ref().expect("checked");
            let w = frame.detail.as_ref().filter(|w| w.mode == DetailMode::Predicted).ok_or("the rig frame has no predicted detail weights")?;
            if w.weights.len() != d.n_examples {
                return Err(format!("the rig frame has {} detail weights, the model {}", w.weights.len(), d.n_examples));
            }
            let w32: Vec<f32> = w.weights.iter().map(|&x| x as f32).collect();
            queue.write_buffer(&d.weights, 0, bytemuck::cast_slice(&w32));
            upload += 4 * w32.len();
        }
        self.last_upload_bytes = upload;

        let (positions, fans, shade_params) = match (&self.detail, detailed) {
            (Some(d), true) => (&d.displaced, &d.fans, &d.shade_params),
            _ => (&self.skinned, &self.base_fans, &self.base_shade_params),
        };
        let shade = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("shade"),
            layout: &self.pipelines[3].get_bind_group_layout(0),
            entries: &[shade_params, positions, &fans.0, &fans.1, vertex_out].iter().enumerate().map(|(i, b)| wgpu::BindGroupEntry { binding: i as u32, resource: b.as_entire_binding() }).collect::<Vec<_>>(),
        });
        let max_groups = device.limits().max_compute_workgroups_per_dimension as usize;
        let groups = |n: usize| n.div_ceil(WORKGROUP).clamp(1, max_groups) as u32;
        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("deform") });
        {
            let timestamp_writes = self.timer.as_ref().map(|t| wgpu::ComputePassTimestampWrites { query_set: &t.queries, beginning_of_pass_write_index: Some(0), end_of_pass_write_index: Some(1) });
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor { label: Some("deform"), timestamp_writes });
            pass.set_pipeline(&self.pipelines[0]);
            pass.set_bind_group(0, &self.skin, &[]);
            pass.dispatch_workgroups(groups(self.n_base), 1, 1);
            if let (Some(d), true) = (&self.detail, detailed) {
                pass.set_pipeline(&self.pipelines[1]);
                pass.set_bind_group(0, &d.subdivide, &[]);
                pass.dispatch_workgroups(groups(d.n_fine), 1, 1);
                pass.set_pipeline(&self.pipelines[2]);
                pass.set_bind_group(0, &d.displace, &[]);
                pass.dispatch_workgroups(groups(d.n_fine), 1, 1);
            }
            pass.set_pipeline(&self.pipelines[3]);
            pass.set_bind_group(0, &shade, &[]);
            pass.dispatch_workgroups(groups(n), 1, 1);
        }
        if let Some(t) = &self.timer {
            encoder.resolve_query_set(&t.queries, 0..2, &t.resolve, 0);
            encoder.copy_buffer_to_buffer(&t.resolve, 0, &t.readback, 0, 16);
        }
        queue.submit([encoder.finish()]);
        Ok(())
    }

    /// The GPU time of the last [`Self::run`] in milliseconds, from timestamp queries (None
    /// where the device has none). Blocks until that frame is done.
    pub fn last_gpu_ms(&self, device: &wgpu::Device) -> Option<f64> {
        let t = self.timer.as_ref()?;
        let ticks: Option<[u64; 2]> = crate::render::map_read(device, &t.readback).then(|| {
            let data = t.readback.slice(..).get_mapped_range();
            let v: &[u64] = bytemuck::cast_slice(&data);
            [v[0], v[1]]
        });
        // Always: a buffer left mapped (or pending) would fail the next frame's copy.
        t.readback.unmap();
        ticks.map(|[a, b]| b.saturating_sub(a) as f64 * t.period_ns as f64 * 1e-6)
    }
}

#[cfg(test)]
mod tests {
    use sparsedeform::detail_layer::DetailMode;
    use sparsedeform::normals::{vertex_normals_of, NormalWeighting};
    use sparsedeform::Vec3;

    use crate::app::ViewerApp;
    use crate::document::Document;
    use crate::fixture;

    fn app(detailed: bool) -> ViewerApp {
        let (gfx, _) = crate::headless::device().expect("a graphics adapter (lavapipe in CI)");
        let (model, track) = if detailed { (fixture::detailed_model(), fixture::detailed_track(5)) } else { (fixture::model(), fixture::track(5)) };
        let doc = Document::new(model, "bar.model".into(), Some(track), None, None).unwrap();
        let mut app = ViewerApp::new(doc, gfx, None);
        app.set_gpu(true).expect("the GPU path runs on this adapter");
        app.show_grid = false;
        app.show_controls = false;
        app
    }

    fn largest_side(points: &[Vec3]) -> f64 {
        let (lo, hi) = crate::render::bounds(points);
        (0..3).map(|d| hi[d] - lo[d]).fold(0.0, f64::max)
    }

    /// The largest position difference over the bbox's largest side, and the largest angle
    /// (radians) between the GPU's normals and the CPU render's.
    fn compare(rows: &[[f32; 6]], cpu: &[Vec3], faces: &[[usize; 3]]) -> (f64, f64) {
        assert_eq!(rows.len(), cpu.len(), "vertex counts");
        let side = largest_side(cpu);
        let dp = rows.iter().zip(cpu).map(|(r, c)| (0..3).map(|d| (r[d] as f64 - c[d]).abs()).fold(0.0, f64::max)).fold(0.0, f64::max);
        let normals = vertex_normals_of(cpu, faces, NormalWeighting::Area);
        let angle = rows
            .iter()
            .zip(&normals)
            .map(|(r, n)| {
                let dot: f64 = (0..3).map(|d| r[3 + d] as f64 * n[d]).sum();
                dot.clamp(-1.0, 1.0).acos()
            })
            .fold(0.0, f64::max);
        (dp / side, angle)
    }

    #[test]
    fn the_gpu_detailed_frame_matches_the_cpu_synthesis() {
        let mut app = app(true);
        for frame in [0, 2, 4] {
            app.set_frame(frame);
            app.update_mesh();
            let rows = app.gpu_vertex_rows().unwrap();
            let (_, cpu) = app.doc.model.synthesize_detailed(&app.pose, DetailMode::Predicted).unwrap();
            let (dp, angle) = compare(&rows, &cpu, app.doc.model.detailed_faces().unwrap());
            eprintln!("detailed frame {frame}: {} vertices, positions within {dp:.2e} of the bbox, normals within {angle:.2e} rad", rows.len());
            assert!(dp <= 1e-5, "frame {frame}: positions differ by {dp:.2e} of the bbox");
            assert!(angle < 1e-3, "frame {frame}: normals differ by {angle:.2e} rad");
            // the detail is really there: the detailed mesh is not the subdivided base
            let base = app.doc.model.synthesize(&app.pose).unwrap();
            let sub = app.doc.model.details().unwrap().subdivision().apply(&base);
            let detail = cpu.iter().zip(&sub).map(|(a, b)| (0..3).map(|d| (a[d] - b[d]).abs()).fold(0.0, f64::max)).fold(0.0, f64::max);
            assert!(detail > 100.0 * dp * largest_side(&cpu), "frame {frame}: the detail ({detail:.2e}) is far above the difference");
        }
        // a frame uploads the rig frame only: 3 rows of 4 floats a bone, a float a weight
        let bones = app.doc.model.lbs_operator().unwrap().n_bones();
        let weights = app.doc.model.details().unwrap().n_examples();
        assert_eq!(app.last_upload_bytes(), 48 * bones + 4 * weights);
    }

    #[test]
    fn the_gpu_bones_only_frame_matches_the_cpu_synthesis() {
        for detailed_model in [false, true] {
            let mut app = app(detailed_model);
            app.details = false;
            app.set_frame(3);
            app.update_mesh();
            let rows = app.gpu_vertex_rows().unwrap();
            let cpu = app.doc.model.synthesize(&app.pose).unwrap();
            let (dp, angle) = compare(&rows, &cpu, app.doc.model.faces());
            assert!(dp <= 1e-5, "positions differ by {dp:.2e} of the bbox");
            assert!(angle < 1e-3, "normals differ by {angle:.2e} rad");
        }
    }

    #[test]
    fn gpu_and_cpu_paths_render_the_same_image() {
        let mut app = app(true);
        app.set_frame(4);
        let gpu = app.snapshot([320, 240]).unwrap();
        app.set_gpu(false).unwrap();
        assert!(!app.gpu_active());
        let cpu = app.snapshot([320, 240]).unwrap();
        let background = &cpu[..4]; // a corner: the bar is framed in the middle
        let covered = cpu.chunks(4).filter(|p| p.iter().zip(background).any(|(&x, &y)| x.abs_diff(y) > 10)).count();
        assert!(covered > 320 * 240 / 50, "the mesh covers {covered} pixels");
        // the same triangles from vertex data equal to f32 rounding: a few edge pixels at most
        let differing = gpu.chunks(4).zip(cpu.chunks(4)).filter(|(a, b)| a.iter().zip(b.iter()).any(|(&x, &y)| x.abs_diff(y) > 2)).count();
        eprintln!("{differing} of {covered} covered pixels differ by more than 2 levels");
        assert!(differing * 1000 <= covered, "{differing} of {covered} pixels differ");
        // and back on: the GPU path again, the same image
        app.set_gpu(true).unwrap();
        assert_eq!(app.snapshot([320, 240]).unwrap(), gpu);
    }

    #[test]
    fn the_rest_frame_shown_after_an_error_is_the_cores_rest_frame() {
        let app = app(true);
        let (gfx, _) = crate::headless::device().unwrap();
        let mut gpu = super::GpuDeformer::new(&gfx.device, &gfx.queue, &app.doc.model).unwrap();
        for detailed in [false, true] {
            let frame = app.rest_rig_frame(detailed);
            let n = gpu.n_vertices(detailed);
            let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC;
            let buffer = gfx.device.create_buffer(&wgpu::BufferDescriptor { label: None, size: 24 * n as u64, usage, mapped_at_creation: false });
            gpu.run(&gfx.device, &gfx.queue, &frame, detailed, &buffer).unwrap();
            let bytes = crate::render::read_buffer(&gfx.device, &gfx.queue, &buffer, 24 * n as u64).unwrap();
            let rows: &[[f32; 6]] = bytemuck::cast_slice(&bytes);
            let cpu = if detailed { app.doc.model.apply_rig_frame_detailed(&frame).unwrap().1 } else { app.doc.model.skin(&frame).unwrap() };
            let faces = if detailed { app.doc.model.detailed_faces().unwrap() } else { app.doc.model.faces() };
            let (dp, angle) = compare(rows, &cpu, faces);
            assert!(dp <= 1e-5 && angle < 1e-3, "detailed {detailed}: {dp:.2e} of the bbox, {angle:.2e} rad");
        }
        let skinned = app.doc.model.skin(&app.rest_rig_frame(false)).unwrap();
        let off = skinned.iter().zip(app.doc.model.rest()).map(|(a, b)| (0..3).map(|d| (a[d] - b[d]).abs()).fold(0.0, f64::max)).fold(0.0, f64::max);
        assert!(off < 1e-12, "bones at rest skin to the rest pose (off by {off:.1e})");
    }

    #[test]
    fn a_rig_frame_of_the_wrong_size_is_refused() {
        let mut app = app(true);
        app.update_mesh();
        let (gfx, _) = crate::headless::device().unwrap();
        let mut gpu = super::GpuDeformer::new(&gfx.device, &gfx.queue, &app.doc.model).unwrap();
        let mut frame = app.doc.rig_frame(&app.pose, true).unwrap();
        let buffer = gfx.device.create_buffer(&wgpu::BufferDescriptor { label: None, size: 24 * gpu.n_vertices(true) as u64, usage: wgpu::BufferUsages::STORAGE, mapped_at_creation: false });
        assert!(gpu.run(&gfx.device, &gfx.queue, &frame, true, &buffer).is_ok());
        let small = gfx.device.create_buffer(&wgpu::BufferDescriptor { label: None, size: 24, usage: wgpu::BufferUsages::STORAGE, mapped_at_creation: false });
        assert!(gpu.run(&gfx.device, &gfx.queue, &frame, true, &small).unwrap_err().contains("fewer than"));
        frame.detail.as_mut().unwrap().weights.pop();
        assert!(gpu.run(&gfx.device, &gfx.queue, &frame, true, &buffer).unwrap_err().contains("detail weights"));
        frame.detail = None;
        assert!(gpu.run(&gfx.device, &gfx.queue, &frame, true, &buffer).unwrap_err().contains("no predicted detail"));
        frame.pose_from_rest.pop();
        assert!(gpu.run(&gfx.device, &gfx.queue, &frame, false, &buffer).unwrap_err().contains("bones"));
    }
}
