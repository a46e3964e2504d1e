//! Offscreen rendering without a window: a wgpu device with no surface (lavapipe works),
//! one-frame PNG screenshots and the frame-time benchmark.

use std::path::Path;
use std::time::Instant;

use crate::app::{Gfx, ViewerApp};

/// A device and queue with no surface, for offscreen rendering; also names the adapter.
pub fn device() -> Result<(Gfx, String), String> {
    let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    let instance = wgpu::Instance::new(&wgpu::InstanceDescriptor { backends, ..Default::default() });
    let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
        power_preference: wgpu::PowerPreference::HighPerformance,
        force_fallback_adapter: false,
        compatible_surface: None,
    }))
    .map_err(|e| format!("no graphics adapter ({e}); without a GPU install a software Vulkan driver (Debian: apt-get install mesa-vulkan-drivers)"))?;
    let info = adapter.get_info();
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("sparsedeform-viewer"),
        // Timestamps for the GPU path's timing, where the adapter has them.
        required_features: adapter.features() & wgpu::Features::TIMESTAMP_QUERY,
        required_limits: limits(&adapter.limits()),
        memory_hints: wgpu::MemoryHints::Performance,
        trace: wgpu::Trace::Off,
    }))
    .map_err(|e| format!("cannot open the graphics device {} ({e})", info.name))?;
    let software = info.device_type == wgpu::DeviceType::Cpu;
    Ok((Gfx { device, queue, samples: crate::render::default_samples(&info), software, egui: None }, format!("{} ({:?})", info.name, info.backend)))
}

/// The limits asked of an adapter: the downlevel defaults at its texture sizes, with the
/// storage buffers of the GPU path (`gpu_deform.rs`: 6 a shader, each up to the adapter's
/// binding size) where it has them.
fn limits(adapter: &wgpu::Limits) -> wgpu::Limits {
    let base = wgpu::Limits::downlevel_defaults().using_resolution(adapter.clone());
    wgpu::Limits {
        max_storage_buffers_per_shader_stage: adapter.max_storage_buffers_per_shader_stage.min(8).max(base.max_storage_buffers_per_shader_stage),
        max_storage_buffer_binding_size: adapter.max_storage_buffer_binding_size.max(base.max_storage_buffer_binding_size),
        max_buffer_size: adapter.max_buffer_size.max(base.max_buffer_size),
        ..base
    }
}

/// Encodes RGBA8 rows as a PNG file, atomically.
pub fn write_png(path: &Path, size: [u32; 2], rgba: &[u8]) -> Result<(), String> {
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, size[0], size[1]);
        encoder.set_color(png::ColorType::Rgba);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_source_srgb(png::SrgbRenderingIntent::Perceptual);
        let mut writer = encoder.write_header().map_err(|e| format!("cannot encode PNG ({e})"))?;
        writer.write_image_data(rgba).map_err(|e| format!("cannot encode PNG ({e})"))?;
    }
    crate::track::atomic_write(path, &bytes)
}

/// Medians and means of a benchmark, milliseconds.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BenchReport {
    pub adapter: String,
    /// MSAA samples.
    pub samples: u32,
    pub vertices: usize,
    pub triangles: usize,
    pub width: u32,
    pub height: u32,
    pub frames: usize,
    /// Where the mesh is synthesised: "gpu" (the CPU predicts the rig frame, compute shaders
    /// apply it) or "cpu" (the core's whole synthesis).
    pub path: String,
    /// Why the GPU path is off, when `path` is "cpu".
    pub gpu_off_reason: Option<String>,
    /// CPU time of the synthesis per frame: the whole synthesis on the CPU path; the rig
    /// frame's prediction, upload and the compute passes' encoding on the GPU path.
    pub synth_ms_median: f64,
    /// Bytes uploaded per frame for the mesh: the rig frame (bones' transforms and detail
    /// weights) on the GPU path, positions and normals on the CPU path.
    pub upload_bytes_per_frame: usize,
    /// GPU time of the compute passes (skinning, subdivision, displacement, normals) per
    /// frame, from timestamp queries; None on the CPU path or without timestamp queries.
    pub gpu_deform_ms_median: Option<f64>,
    /// Upload, draw and wait for the GPU per frame.
    pub render_ms_median: f64,
    /// The CPU part of the render: normals, upload, encoding and submission.
    pub render_cpu_ms_median: f64,
    /// Synthesis plus render per frame.
    pub frame_ms_median: f64,
    pub frame_ms_mean: f64,
    /// Playback rate reached with a new pose every frame, 1000 / median frame time.
    pub fps_median: f64,
    /// Render only (pose fixed, e.g. while orbiting): 1000 / median render time.
    pub render_fps_median: f64,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n == 0 { f64::NAN } else if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

/// Plays `frames` track frames (cycling) through synthesis and offscreen rendering, timing
/// each stage; two warm-up frames are not counted.
pub fn bench(app: &mut ViewerApp, adapter: String, size: [u32; 2], frames: usize) -> BenchReport {
    let n = app.doc.n_frames();
    let (mut synth, mut cpu, mut render, mut total, mut gpu) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut upload = 0;
    for i in 0..frames + 2 {
        app.set_frame((i + 1) % n);
        let t0 = Instant::now();
        app.update_mesh();
        let t1 = Instant::now();
        app.render_scene(size);
        let t1b = Instant::now();
        app.wait_gpu();
        let t2 = Instant::now();
        if i >= 2 {
            synth.push((t1 - t0).as_secs_f64() * 1e3);
            cpu.push((t1b - t1).as_secs_f64() * 1e3);
            render.push((t2 - t1).as_secs_f64() * 1e3);
            total.push((t2 - t0).as_secs_f64() * 1e3);
            upload = app.last_upload_bytes();
            gpu.extend(app.last_gpu_deform_ms());
        }
    }
    let mean = total.iter().sum::<f64>() / total.len().max(1) as f64;
    let (s, r, t) = (median(synth), median(render), median(total));
    BenchReport {
        adapter,
        samples: app.samples(),
        vertices: app.n_vertices(),
        triangles: app.doc.model.faces().len(),
        width: size[0],
        height: size[1],
        frames,
        path: if app.gpu_active() { "gpu" } else { "cpu" }.to_string(),
        gpu_off_reason: app.gpu_off_reason.clone(),
        synth_ms_median: s,
        upload_bytes_per_frame: upload,
        gpu_deform_ms_median: (!gpu.is_empty()).then(|| median(gpu)),
        render_ms_median: r,
        render_cpu_ms_median: median(cpu),
        frame_ms_median: t,
        frame_ms_mean: mean,
        fps_median: 1e3 / t,
        render_fps_median: 1e3 / r,
    }
}
