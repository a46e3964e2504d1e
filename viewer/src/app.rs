//! The viewer's state and its egui UI: playback, the 3D view's camera gestures, picking and
//! dragging control points (or IK end effectors), the timeline of keys and saving the track.
//!
//! [`ViewerApp::ui`] is the whole app for one egui frame, so the window (eframe) and the tests
//! (a bare `egui::Context` fed synthetic input) drive the very same code.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use egui::{Color32, Pos2, Rect, Sense, Stroke, Vec2};
use sparsedeform::detail_layer::DetailMode;
use sparsedeform::rig_frame::{DetailWeights, RigFrame};
use sparsedeform::rigid_alignment::RigidTransform;
use sparsedeform::Vec3;

use crate::camera::Camera;
use crate::document::{Document, SKIN};
use crate::gpu_deform::GpuDeformer;
use crate::ik_mode::IkRig;
use crate::render::{bounds, Dot, Scene, SceneRenderer};

/// The device the scene is drawn with, and egui's renderer when there is a window to show it in.
pub struct Gfx {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    /// MSAA samples of the 3D view (see [`crate::render::default_samples`]).
    pub samples: u32,
    /// Whether the adapter is a software rasteriser (lavapipe): there the compute shaders
    /// run on the same CPU cores, slower than the core's synthesis, so the GPU path is off
    /// unless asked for.
    pub software: bool,
    pub egui: Option<Arc<egui::mutex::RwLock<egui_wgpu::Renderer>>>,
}

impl Gfx {
    /// The window's device and egui renderer, from eframe.
    pub fn from_render_state(rs: &egui_wgpu::RenderState) -> Gfx {
        let info = rs.adapter.get_info();
        Gfx {
            device: rs.device.clone(),
            queue: rs.queue.clone(),
            samples: crate::render::default_samples(&info),
            software: info.device_type == wgpu::DeviceType::Cpu,
            egui: Some(rs.renderer.clone()),
        }
    }
}

/// What dragging in the 3D view with the left button does when it starts on a dot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Look only: left drags orbit.
    View,
    /// Drag any control point.
    Edit,
    /// Drag an end effector; IK drives every control point.
    Ik,
}

/// A point being dragged: which (control index), where the drag started.
#[derive(Debug, Clone, Copy)]
struct Drag {
    control: usize,
    anchor: Vec3,
}

/// Smoothed timings shown in the view, milliseconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct Timings {
    pub synth_ms: f64,
    pub draw_ms: f64,
    pub frame_ms: f64,
}

fn smooth(old: f64, new: f64) -> f64 {
    if old == 0.0 { new } else { 0.9 * old + 0.1 * new }
}

/// The viewer.
pub struct ViewerApp {
    pub doc: Document,
    pub camera: Camera,
    gfx: Gfx,
    scene: SceneRenderer,
    texture: Option<egui::TextureId>,
    // playback
    pub frame: usize,
    pub playing: bool,
    pub speed: f32,
    pub looping: bool,
    clock: f64,
    // display
    pub wireframe: bool,
    pub bone_colors: bool,
    pub show_controls: bool,
    pub show_grid: bool,
    pub details: bool,
    pub show_joints: bool,
    // editing
    pub mode: Mode,
    pub auto_key: bool,
    drag: Option<Drag>,
    hover: Option<usize>,
    /// Edited control positions not (yet) keyed at the current frame.
    pending: Option<Vec<Vec3>>,
    pub ik: Option<IkRig>,
    // derived
    /// The control positions shown, #K.
    pub pose: Vec<Vec3>,
    /// The mesh shown, #V, on the CPU path (empty on the GPU path: see
    /// [`Self::shown_vertices`]).
    pub vertices: Vec<Vec3>,
    /// The CPU path's next output and its base scratch, reused between frames.
    spare: Vec<Vec3>,
    base_scratch: Vec<Vec3>,
    /// The GPU path (`gpu_deform.rs`): None synthesises on the CPU.
    gpu: Option<GpuDeformer>,
    /// Whether the GPU path has written a frame into the current vertex buffer.
    gpu_drawn: bool,
    /// Why the GPU path is off, when it is.
    pub gpu_off_reason: Option<String>,
    needs_synth: bool,
    colors_dirty: bool,
    /// Whether the mesh uploaded is the detailed one (else the base).
    shown_detailed: bool,
    /// The 3D view's rect in egui points (last frame).
    pub view_rect: Rect,
    pub timings: Timings,
    pub status: String,
    pub save_path: String,
}

impl ViewerApp {
    /// The viewer over an open document; `ik` (from a skeleton) enables IK mode.
    pub fn new(doc: Document, gfx: Gfx, ik: Option<IkRig>) -> ViewerApp {
        let mut scene = SceneRenderer::new(&gfx.device, gfx.samples);
        let colors = vec![SKIN; doc.model.rest().len()];
        scene.set_mesh(&gfx.device, doc.model.rest().len(), doc.model.rest(), doc.model.faces(), &colors);
        let (gpu, gpu_off_reason) = if gfx.software {
            (None, Some("the adapter is a software rasteriser, where the CPU synthesis is faster".to_string()))
        } else {
            match GpuDeformer::new(&gfx.device, &gfx.queue, &doc.model) {
                Ok(g) => (Some(g), None),
                Err(e) => (None, Some(e)),
            }
        };
        let (lo, hi) = bounds(doc.model.rest());
        let save_path = default_save_path(&doc);
        let mut app = ViewerApp {
            camera: Camera::framing(lo, hi),
            gfx,
            scene,
            texture: None,
            frame: 0,
            playing: false,
            speed: 1.0,
            looping: true,
            clock: 0.0,
            wireframe: false,
            bone_colors: false,
            show_controls: true,
            show_grid: true,
            details: true,
            show_joints: true,
            mode: if ik.is_some() { Mode::Ik } else { Mode::View },
            auto_key: true,
            drag: None,
            hover: None,
            pending: None,
            ik,
            pose: Vec::new(),
            vertices: Vec::new(),
            spare: Vec::new(),
            base_scratch: Vec::new(),
            gpu,
            gpu_drawn: false,
            gpu_off_reason,
            needs_synth: true,
            colors_dirty: false,
            shown_detailed: false,
            view_rect: Rect::NOTHING,
            timings: Timings::default(),
            status: String::new(),
            save_path,
            doc,
        };
        app.update_mesh();
        app
    }

    /// Jumps to `frame` (clamped), dropping unkeyed edits.
    pub fn set_frame(&mut self, frame: usize) {
        let frame = frame.min(self.doc.n_frames() - 1);
        if frame != self.frame {
            self.frame = frame;
            self.pending = None;
            self.needs_synth = true;
        }
    }

    /// Vertices of the mesh shown.
    pub fn n_vertices(&self) -> usize {
        self.scene.n_vertices()
    }

    /// Whether the mesh is synthesised on the GPU (`gpu_deform.rs`) rather than the CPU.
    pub fn gpu_active(&self) -> bool {
        self.gpu.is_some()
    }

    /// Switches the GPU path off (the CPU synthesis, as `synth` and Python run it) or back
    /// on; an error says why it cannot be on.
    pub fn set_gpu(&mut self, on: bool) -> Result<(), String> {
        if on == self.gpu.is_some() {
            return Ok(());
        }
        if on {
            self.gpu = Some(GpuDeformer::new(&self.gfx.device, &self.gfx.queue, &self.doc.model)?);
            self.gpu_drawn = false;
            self.gpu_off_reason = None;
            self.vertices.clear();
        } else {
            self.gpu = None;
            self.gpu_off_reason = Some("switched off".into());
        }
        self.needs_synth = true;
        Ok(())
    }

    /// Bytes the last frame uploaded to the GPU: the rig frame on the GPU path, the
    /// positions and normals on the CPU path.
    pub fn last_upload_bytes(&self) -> usize {
        match &self.gpu {
            Some(g) => g.last_upload_bytes,
            None => 24 * self.vertices.len(),
        }
    }

    /// The GPU time of the last frame's synthesis in milliseconds (the GPU path, on devices
    /// with timestamp queries); blocks until it is done.
    pub fn last_gpu_deform_ms(&self) -> Option<f64> {
        self.gpu.as_ref()?.last_gpu_ms(&self.gfx.device)
    }

    /// The mesh shown (#V): [`Self::vertices`] on the CPU path, read back from the GPU on
    /// the GPU path (blocks).
    pub fn shown_vertices(&self) -> Vec<Vec3> {
        if self.gpu.is_none() || self.scene.n_vertices() == 0 {
            return self.vertices.clone();
        }
        let rows = self.scene.read_vertices(&self.gfx.device, &self.gfx.queue).unwrap_or_default();
        rows.iter().map(|r| [r[0] as f64, r[1] as f64, r[2] as f64]).collect()
    }

    /// The GPU path's vertex buffer read back: positions and normals (#V); None on the CPU
    /// path.
    pub fn gpu_vertex_rows(&self) -> Option<Vec<[f32; 6]>> {
        self.gpu.as_ref()?;
        self.scene.read_vertices(&self.gfx.device, &self.gfx.queue)
    }

    /// The rest pose as a rig frame: every bone at rest and, `detailed`, the mean detail.
    pub(crate) fn rest_rig_frame(&self, detailed: bool) -> RigFrame {
        let bones = self.doc.model.lbs_operator().map_or(0, |l| l.n_bones());
        let examples = self.doc.model.details().map_or(0, |d| d.n_examples());
        RigFrame {
            pose_from_rest: vec![RigidTransform::identity(); bones],
            detail: detailed.then(|| DetailWeights { mode: DetailMode::Predicted, weights: vec![0.0; examples] }),
        }
    }

    /// Uploads the topology of the detailed (or base) mesh when the shown one changes; the
    /// grid goes under `points` (None: the rest pose).
    fn show_topology(&mut self, detailed: bool, n: usize, points: Option<&[Vec3]>) {
        if detailed != self.shown_detailed || n != self.scene.n_vertices() {
            let faces = match self.doc.model.detailed_faces() {
                Some(f) if detailed => f,
                _ => self.doc.model.faces(),
            };
            let points = points.unwrap_or(self.doc.model.rest());
            self.scene.set_mesh(&self.gfx.device, n, points, faces, &vec![SKIN; n]);
            self.gpu_drawn = false;
            self.shown_detailed = detailed;
            self.colors_dirty = true;
        }
    }

    /// Re-synthesises the mesh if the pose changed: bone-only while dragging, details otherwise.
    pub fn update_mesh(&mut self) {
        if !self.needs_synth {
            return;
        }
        self.needs_synth = false;
        self.pose = self.pending.clone().unwrap_or_else(|| self.doc.pose(self.frame));
        let start = Instant::now();
        let want_details = self.details && self.drag.is_none() && self.doc.has_details();
        if let Some(gpu) = &self.gpu {
            // The CPU predicts the rig frame; the GPU skins, subdivides, displaces and shades.
            let detailed = want_details && gpu.has_details();
            let n = gpu.n_vertices(detailed);
            let fresh = detailed != self.shown_detailed || n != self.scene.n_vertices() || !self.gpu_drawn;
            let frame = match self.doc.rig_frame(&self.pose, detailed) {
                Ok(frame) => Some(frame),
                Err(e) => {
                    self.status = e;
                    // As the CPU path: keep the mesh shown, or show the rest pose (every bone
                    // at rest, the mean detail) where there is none yet.
                    fresh.then(|| self.rest_rig_frame(detailed))
                }
            };
            if let Some(frame) = frame {
                self.show_topology(detailed, n, None);
                let (gpu, scene) = (self.gpu.as_mut().expect("checked"), &self.scene);
                let buffer = scene.vertex_buffer().expect("a mesh is always uploaded");
                match gpu.run(&self.gfx.device, &self.gfx.queue, &frame, detailed, buffer) {
                    Ok(()) => self.gpu_drawn = true,
                    Err(e) => self.status = format!("GPU synthesis failed: {e}"),
                }
            }
        } else {
            // Into the spare buffer, swapped in on success: no allocation per frame, and the
            // mesh shown stays whole when a synthesis fails.
            let (mut v, mut base) = (std::mem::take(&mut self.spare), std::mem::take(&mut self.base_scratch));
            let result = self.doc.synthesize_into(&self.pose, want_details, &mut v, &mut base);
            self.base_scratch = base;
            match result {
                Ok(()) => {
                    // Details on or off switch the topology: upload the other mesh.
                    let detailed = v.len() != self.doc.model.rest().len();
                    self.show_topology(detailed, v.len(), Some(&v));
                    self.spare = std::mem::replace(&mut self.vertices, v);
                }
                Err(e) => {
                    self.spare = v;
                    self.status = e;
                    if self.vertices.is_empty() {
                        self.vertices = self.doc.model.rest().to_vec();
                        self.show_topology(false, self.vertices.len(), None);
                    }
                }
            }
        }
        self.timings.synth_ms = smooth(self.timings.synth_ms, start.elapsed().as_secs_f64() * 1e3);
    }

    /// Sets a key at the current frame from the pose shown.
    pub fn set_key(&mut self) {
        let pose = self.pose.clone();
        self.doc.set_key(self.frame, &pose);
        self.pending = None;
        self.status = format!("key set at frame {}", self.frame);
    }

    /// Removes the key at the current frame.
    pub fn delete_key(&mut self) {
        self.doc.keys.remove(self.frame);
        self.pending = None;
        self.needs_synth = true;
    }

    /// Writes the edited track to [`Self::save_path`] in the project's track format.
    pub fn save_track(&mut self) -> Result<(), String> {
        let path = PathBuf::from(&self.save_path);
        self.doc.edited_track().save(&path)?;
        self.status = format!("saved {}", path.display());
        Ok(())
    }

    /// The control indices that can be picked in the current mode.
    fn pickable(&self) -> Vec<usize> {
        match self.mode {
            Mode::View => Vec::new(),
            Mode::Edit => (0..self.pose.len()).collect(),
            Mode::Ik => self.ik.as_ref().map(|r| r.end_effectors().to_vec()).unwrap_or_default(),
        }
    }

    /// The pickable control nearest to `pixel` (view-local points) within `radius` points.
    pub fn pick(&self, pixel: [f32; 2], size: [f32; 2], radius: f32) -> Option<usize> {
        let mut best = None;
        let mut best_d = radius;
        for c in self.pickable() {
            if let Some((p, _)) = self.camera.project(self.pose[c], size) {
                let d = ((p[0] - pixel[0]).powi(2) + (p[1] - pixel[1]).powi(2)).sqrt();
                if d <= best_d {
                    best_d = d;
                    best = Some(c);
                }
            }
        }
        best
    }

    /// Moves control `control` to `target`: directly in edit mode, through IK in IK mode.
    pub fn move_control(&mut self, control: usize, target: Vec3) {
        let mut pose = self.pending.clone().unwrap_or_else(|| self.pose.clone());
        match (self.mode, &self.ik) {
            (Mode::Ik, Some(rig)) => match rig.solve(&pose, control, target) {
                Ok(solved) => pose = solved,
                Err(e) => self.status = e,
            },
            _ => pose[control] = target,
        }
        self.pending = Some(pose);
        self.needs_synth = true;
    }

    fn end_drag(&mut self) {
        if self.drag.take().is_some() {
            self.needs_synth = true; // now with details
            if self.auto_key && self.pending.is_some() {
                self.pose = self.pending.clone().unwrap_or_default();
                self.set_key();
            }
        }
    }

    /// Advances playback by `dt` seconds of wall time.
    fn advance(&mut self, dt: f64) {
        self.clock += dt * self.speed as f64 * self.doc.track.fps;
        let n = self.doc.n_frames();
        let steps = self.clock.floor();
        if steps >= 1.0 {
            self.clock -= steps;
            let next = self.frame + steps as usize;
            if next >= n {
                if self.looping {
                    self.set_frame(next % n);
                } else {
                    self.set_frame(n - 1);
                    self.playing = false;
                }
            } else {
                self.set_frame(next);
            }
        }
    }

    /// The dots, segments and mesh of the current state, drawn at `size` pixels.
    pub fn render_scene(&mut self, size: [u32; 2]) {
        self.update_mesh();
        if self.colors_dirty {
            self.colors_dirty = false;
            let bones = if self.shown_detailed { &self.doc.detailed_bone_colors } else { &self.doc.bone_colors };
            let n = self.scene.n_vertices();
            let colors = match (bones, self.bone_colors) {
                (Some(c), true) if c.len() == n => c.clone(),
                _ => vec![SKIN; n],
            };
            self.scene.set_colors(&self.gfx.queue, &colors);
        }
        let mut dots = Vec::new();
        let mut segments = Vec::new();
        let effectors = self.ik.as_ref().map(|r| r.end_effectors().to_vec()).unwrap_or_default();
        if self.mode == Mode::Ik && self.ik.is_some() {
            if self.show_joints {
                if let Some(s) = &self.doc.skeleton {
                    for (a, b) in s.segments() {
                        segments.push((self.pose[a], self.pose[b], [0.9, 0.75, 0.2]));
                    }
                }
                for c in self.ik.as_ref().map(|r| r.internal_controls()).unwrap_or_default() {
                    dots.push(Dot { position: self.pose[c], color: [0.25, 0.6, 0.95], radius: 4.0 });
                }
            }
            for &c in &effectors {
                dots.push(Dot { position: self.pose[c], color: self.dot_color(c, [1.0, 0.35, 0.1]), radius: 8.0 });
            }
        } else if self.show_controls {
            let base = if self.mode == Mode::Edit { [1.0, 0.45, 0.1] } else { [0.85, 0.85, 0.3] };
            for (c, &p) in self.pose.iter().enumerate() {
                dots.push(Dot { position: p, color: self.dot_color(c, base), radius: 6.0 });
            }
        }
        let start = Instant::now();
        let vertices = if self.gpu.is_some() { None } else { Some(&self.vertices[..]) };
        let scene = Scene { camera: &self.camera, vertices, wireframe: self.wireframe, grid: self.show_grid, segments: &segments, dots: &dots };
        self.scene.render(&self.gfx.device, &self.gfx.queue, size, &scene);
        self.timings.draw_ms = smooth(self.timings.draw_ms, start.elapsed().as_secs_f64() * 1e3);
    }

    fn dot_color(&self, c: usize, base: [f32; 3]) -> [f32; 3] {
        if self.drag.is_some_and(|d| d.control == c) {
            [1.0, 1.0, 0.2]
        } else if self.hover == Some(c) {
            [1.0, 1.0, 1.0]
        } else {
            base
        }
    }

    /// Renders the current state offscreen and reads it back: RGBA8 sRGB rows, top first.
    pub fn snapshot(&mut self, size: [u32; 2]) -> Result<Vec<u8>, String> {
        self.render_scene(size);
        self.scene.read_output(&self.gfx.device, &self.gfx.queue).map(|(_, px)| px).ok_or_else(|| "could not read the rendered frame back".to_string())
    }

    /// Waits until the GPU has finished the submitted work (for timing).
    pub fn wait_gpu(&self) {
        let _ = self.gfx.device.poll(wgpu::PollType::Wait);
    }

    /// MSAA samples of the 3D view.
    pub fn samples(&self) -> u32 {
        self.gfx.samples
    }

    /// Marks the mesh colours for re-upload (after toggling bone colours).
    pub fn refresh_colors(&mut self) {
        self.colors_dirty = true;
    }

    /// The whole UI for one egui frame.
    pub fn ui(&mut self, ctx: &egui::Context) {
        let dt = ctx.input(|i| i.unstable_dt) as f64;
        self.timings.frame_ms = smooth(self.timings.frame_ms, dt * 1e3);
        if self.playing {
            self.advance(dt.min(0.25));
            ctx.request_repaint();
        }
        egui::TopBottomPanel::top("toolbar").show(ctx, |ui| self.toolbar(ui));
        egui::TopBottomPanel::bottom("timeline").show(ctx, |ui| self.timeline(ui));
        egui::CentralPanel::default().frame(egui::Frame::NONE).show(ctx, |ui| self.view(ui));
    }

    fn toolbar(&mut self, ui: &mut egui::Ui) {
        ui.horizontal_wrapped(|ui| {
            if ui.button(if self.playing { "⏸ Pause" } else { "▶ Play" }).clicked() {
                self.playing = !self.playing;
                self.clock = 0.0;
            }
            ui.checkbox(&mut self.looping, "loop");
            ui.add(egui::Slider::new(&mut self.speed, 0.1..=4.0).logarithmic(true).text("speed"));
            ui.separator();
            ui.label("mode");
            ui.selectable_value(&mut self.mode, Mode::View, "View");
            ui.selectable_value(&mut self.mode, Mode::Edit, "Edit").on_hover_text("drag control points in the camera-parallel plane");
            let ik = ui.add_enabled(self.ik.is_some(), egui::Button::selectable(self.mode == Mode::Ik, "IK"));
            let ik = ik.on_hover_text("drag the end effectors; IK drives every control point").on_disabled_hover_text("open a skeleton (--ik skeleton.json) for IK mode");
            if ik.clicked() {
                self.mode = Mode::Ik;
            }
            ui.separator();
            let has_details = self.doc.has_details();
            let mut shown = self.details && has_details;
            let details = ui.add_enabled(has_details, egui::Checkbox::new(&mut shown, "details"));
            if has_details {
                self.details = shown;
            }
            if details.on_disabled_hover_text("this model has no detail layer: it shows the large-scale (bone) deformation").changed() {
                self.needs_synth = true;
            }
            ui.checkbox(&mut self.wireframe, "wireframe");
            let bones = ui.add_enabled(self.doc.bone_colors.is_some(), egui::Checkbox::new(&mut self.bone_colors, "bones"));
            if bones.on_hover_text("colour by abstract bone (Fig. 4a)").on_disabled_hover_text("this model has no abstract bones").changed() {
                self.colors_dirty = true;
            }
            ui.checkbox(&mut self.show_controls, "controls");
            if self.ik.is_some() {
                ui.checkbox(&mut self.show_joints, "joints");
            }
            ui.checkbox(&mut self.show_grid, "grid");
        });
    }

    fn timeline(&mut self, ui: &mut egui::Ui) {
        let n = self.doc.n_frames();
        ui.horizontal(|ui| {
            ui.label(format!("frame {:>4} / {}", self.frame, n - 1));
            let keyed = self.doc.keys.contains(self.frame);
            if ui.button("Set key").on_hover_text("key the pose shown at this frame").clicked() {
                self.set_key();
            }
            if ui.add_enabled(keyed, egui::Button::new("Delete key")).clicked() {
                self.delete_key();
            }
            ui.checkbox(&mut self.auto_key, "auto key").on_hover_text("key the frame when a drag ends");
            ui.separator();
            ui.add(egui::TextEdit::singleline(&mut self.save_path).desired_width(260.0));
            if ui.button("Save track").on_hover_text(".npz or .csv, the project's track format").clicked() {
                if let Err(e) = self.save_track() {
                    self.status = e;
                }
            }
            ui.label(&self.status);
        });
        // The scrub bar: frames left to right, keys as diamonds, the current frame as a line.
        let (rect, response) = ui.allocate_exact_size(Vec2::new(ui.available_width(), 26.0), Sense::click_and_drag());
        let painter = ui.painter_at(rect);
        painter.rect_filled(rect, 3.0, Color32::from_gray(32));
        let x_of = |f: usize| rect.left() + 6.0 + (rect.width() - 12.0) * f as f32 / (n - 1).max(1) as f32;
        for f in self.doc.keys.frames() {
            let c = Pos2::new(x_of(f), rect.center().y);
            let d = 5.0;
            painter.add(egui::Shape::convex_polygon(
                vec![c + Vec2::new(0.0, -d), c + Vec2::new(d, 0.0), c + Vec2::new(0.0, d), c + Vec2::new(-d, 0.0)],
                Color32::from_rgb(240, 190, 40),
                Stroke::NONE,
            ));
        }
        let x = x_of(self.frame);
        painter.line_segment([Pos2::new(x, rect.top()), Pos2::new(x, rect.bottom())], Stroke::new(2.0, Color32::from_rgb(90, 170, 255)));
        if let Some(p) = response.interact_pointer_pos() {
            if response.clicked() || response.dragged() {
                let t = ((p.x - rect.left() - 6.0) / (rect.width() - 12.0)).clamp(0.0, 1.0);
                self.set_frame((t * (n - 1) as f32).round() as usize);
            }
        }
    }

    fn view(&mut self, ui: &mut egui::Ui) {
        let (rect, response) = ui.allocate_exact_size(ui.available_size(), Sense::click_and_drag());
        self.view_rect = rect;
        let size = [rect.width().max(1.0), rect.height().max(1.0)];
        let local = |p: Pos2| [p.x - rect.left(), p.y - rect.top()];
        let (modifiers, press_origin, scroll) = ui.input(|i| (i.modifiers, i.pointer.press_origin(), i.smooth_scroll_delta.y));

        self.hover = if self.drag.is_none() { response.hover_pos().and_then(|p| self.pick(local(p), size, 10.0)) } else { self.hover };
        if response.drag_started_by(egui::PointerButton::Primary) && !modifiers.alt && self.mode != Mode::View {
            let origin = press_origin.unwrap_or_else(|| response.interact_pointer_pos().unwrap_or_default());
            if let Some(c) = self.pick(local(origin), size, 10.0) {
                self.drag = Some(Drag { control: c, anchor: self.pose[c] });
                self.playing = false;
            }
        }
        if let Some(drag) = self.drag {
            if let Some(p) = response.interact_pointer_pos() {
                let target = self.camera.on_parallel_plane(drag.anchor, local(p), size);
                self.move_control(drag.control, target);
            }
            if response.drag_stopped() || !ui.input(|i| i.pointer.any_down()) {
                self.end_drag();
            }
        } else {
            let d = response.drag_delta();
            // Maya: Alt+LMB orbit, Alt+MMB pan, Alt+RMB dolly; the same without Alt, and
            // Shift+LMB pans (for a mouse without a middle button).
            if response.dragged_by(egui::PointerButton::Primary) {
                if modifiers.shift {
                    self.camera.pan(d.x, d.y, size[1]);
                } else {
                    self.camera.orbit(d.x, d.y);
                }
            } else if response.dragged_by(egui::PointerButton::Middle) {
                self.camera.pan(d.x, d.y, size[1]);
            } else if response.dragged_by(egui::PointerButton::Secondary) {
                self.camera.zoom(((d.x + d.y) * 0.01).exp());
            }
            if response.hovered() && scroll != 0.0 {
                self.camera.zoom((scroll * 0.002).exp());
            }
            let typing = ui.ctx().wants_keyboard_input(); // keys go to the save-path field
            if response.double_clicked() || (!typing && ui.input(|i| i.key_pressed(egui::Key::F))) {
                let (lo, hi) = bounds(&self.shown_vertices());
                let keep = (self.camera.yaw, self.camera.pitch);
                self.camera = Camera::framing(lo, hi);
                (self.camera.yaw, self.camera.pitch) = keep;
            }
        }
        if !ui.ctx().wants_keyboard_input() && ui.input(|i| i.key_pressed(egui::Key::Space)) {
            self.playing = !self.playing;
        }

        let ppp = ui.ctx().pixels_per_point();
        let px = [(size[0] * ppp).round() as u32, (size[1] * ppp).round() as u32];
        let resized = self.scene.needs_resize(px);
        self.render_scene(px);
        if let (Some(egui_renderer), Some(view)) = (&self.gfx.egui, self.scene.egui_view()) {
            let mut r = egui_renderer.write();
            match self.texture {
                Some(id) if resized => r.update_egui_texture_from_wgpu_texture(&self.gfx.device, view, wgpu::FilterMode::Linear, id),
                Some(_) => {}
                None => self.texture = Some(r.register_native_texture(&self.gfx.device, view, wgpu::FilterMode::Linear)),
            }
        }
        let painter = ui.painter_at(rect);
        if let Some(id) = self.texture {
            painter.image(id, rect, Rect::from_min_max(Pos2::ZERO, Pos2::new(1.0, 1.0)), Color32::WHITE);
        }
        let t = self.timings;
        let fps = if t.frame_ms > 0.0 { 1e3 / t.frame_ms } else { 0.0 };
        let text = format!(
            "{} vertices{} · synth {:.1} ms · draw {:.1} ms · frame {:.1} ms ({fps:.0} fps){}",
            self.scene.n_vertices(),
            if self.gpu.is_some() { " (GPU)" } else { " (CPU)" },
            t.synth_ms,
            t.draw_ms,
            t.frame_ms,
            if self.drag.is_some() { " · bones only while dragging" } else { "" }
        );
        painter.text(rect.left_top() + Vec2::new(8.0, 6.0), egui::Align2::LEFT_TOP, text, egui::FontId::monospace(12.0), Color32::from_gray(210));
    }
}

/// `TRACK_edited.npz` beside the track, or `edited_track.npz` beside the model.
fn default_save_path(doc: &Document) -> String {
    match &doc.track_path {
        Some(p) => {
            let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_else(|| "track".into());
            p.with_file_name(format!("{stem}_edited.npz")).display().to_string()
        }
        None => doc.model_path.with_file_name("edited_track.npz").display().to_string(),
    }
}

impl eframe::App for ViewerApp {
    fn update(&mut self, ctx: &egui::Context, _frame: &mut eframe::Frame) {
        self.ui(ctx);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{fixture, headless};
    use egui::{Event, Modifiers, PointerButton, RawInput};

    fn app(frames: usize) -> ViewerApp {
        let (gfx, _) = headless::device().expect("a graphics adapter (lavapipe in CI)");
        let doc = Document::new(fixture::model(), "bar.model".into(), Some(fixture::track(frames)), None, None).unwrap();
        ViewerApp::new(doc, gfx, None)
    }

    #[test]
    fn the_cpu_path_reusing_its_buffers_gives_the_cores_meshes() {
        let (gfx, _) = headless::device().expect("a graphics adapter (lavapipe in CI)");
        let doc = Document::new(fixture::detailed_model(), "bar.model".into(), Some(fixture::detailed_track(5)), None, None).unwrap();
        let mut app = ViewerApp::new(doc, gfx, None);
        app.set_gpu(false).unwrap();
        // frames, details off and on again: each mesh written over the previous buffers
        for (frame, details) in [(1, true), (4, true), (2, false), (3, true), (0, true)] {
            app.details = details;
            app.set_frame(frame);
            app.needs_synth = true;
            app.update_mesh();
            let expected = if details { app.doc.model.synthesize_detailed(&app.pose, DetailMode::Predicted).unwrap().1 } else { app.doc.model.synthesize(&app.pose).unwrap() };
            assert_eq!(app.vertices, expected, "frame {frame}, details {details}");
            assert_eq!(app.n_vertices(), expected.len());
        }
    }

    /// One egui frame of the whole app, 900 × 700 points, with these input events.
    fn step(ctx: &egui::Context, app: &mut ViewerApp, events: Vec<Event>) {
        let input = RawInput { screen_rect: Some(Rect::from_min_size(Pos2::ZERO, Vec2::new(900.0, 700.0))), events, ..Default::default() };
        let _ = ctx.run(input, |ctx| app.ui(ctx));
    }

    /// Share of pixels that differ from the background colour.
    fn coverage(px: &[u8]) -> f64 {
        let bg = &px[..4]; // the corner is background
        px.chunks_exact(4).filter(|p| p.iter().zip(bg).any(|(a, b)| a.abs_diff(*b) > 8)).count() as f64 / (px.len() / 4) as f64
    }

    fn differing(a: &[u8], b: &[u8]) -> usize {
        a.chunks_exact(4).zip(b.chunks_exact(4)).filter(|(p, q)| p.iter().zip(*q).any(|(x, y)| x.abs_diff(*y) > 8)).count()
    }

    #[test]
    fn starts_headless_and_renders_the_mesh() {
        let mut app = app(5);
        let ctx = egui::Context::default();
        step(&ctx, &mut app, vec![]);
        step(&ctx, &mut app, vec![]);
        assert!(app.view_rect.width() > 500.0 && app.view_rect.height() > 400.0, "the 3D view fills the window: {:?}", app.view_rect);
        app.show_grid = false;
        app.show_controls = false;
        let px = app.snapshot([320, 240]).unwrap();
        assert_eq!(px.len(), 320 * 240 * 4);
        let c = coverage(&px);
        // The framed bar is long and thin: a few percent of the image up to a fifth.
        assert!((0.02..0.5).contains(&c), "mesh covers {:.1}% of the image", 100.0 * c);
        // The centre of the framed mesh is the bar itself, lit (not background, not black).
        let centre = &px[(120 * 320 + 160) * 4..][..4];
        assert!(centre[..3].iter().any(|&v| v > 40), "centre pixel {centre:?}");
    }

    #[test]
    fn different_track_frames_give_different_images() {
        let mut app = app(5);
        app.show_grid = false;
        let first = app.snapshot([200, 150]).unwrap();
        let again = app.snapshot([200, 150]).unwrap();
        assert_eq!(differing(&first, &again), 0, "rendering is deterministic");
        app.set_frame(4);
        let last = app.snapshot([200, 150]).unwrap();
        assert!(differing(&first, &last) > 200, "{} pixels differ", differing(&first, &last));
    }

    #[test]
    fn playback_advances_and_loops() {
        let mut app = app(4);
        app.playing = true;
        app.advance(2.0 / 30.0 + 1e-6);
        assert_eq!(app.frame, 2);
        app.advance(3.0 / 30.0);
        assert_eq!(app.frame, 1, "wraps around with loop on");
        app.looping = false;
        app.advance(10.0);
        assert_eq!((app.frame, app.playing), (3, false), "stops on the last frame");
    }

    #[test]
    fn dragging_a_control_point_moves_the_mesh_and_sets_a_key() {
        let mut app = app(5);
        app.mode = Mode::Edit;
        let ctx = egui::Context::default();
        step(&ctx, &mut app, vec![]);
        step(&ctx, &mut app, vec![]); // panels settle on the second frame
        let before = app.shown_vertices();
        let control = 4; // the far end of the bar
        let rect = app.view_rect;
        let (p, _) = app.camera.project(app.pose[control], [rect.width(), rect.height()]).unwrap();
        let start = rect.min + Vec2::new(p[0], p[1]);
        let press = |pressed, pos| Event::PointerButton { pos, button: PointerButton::Primary, pressed, modifiers: Modifiers::NONE };
        step(&ctx, &mut app, vec![Event::PointerMoved(start)]);
        step(&ctx, &mut app, vec![press(true, start)]);
        let mut pos = start;
        for _ in 0..6 {
            pos += Vec2::new(0.0, -12.0);
            step(&ctx, &mut app, vec![Event::PointerMoved(pos)]);
        }
        assert!(app.drag.is_some(), "the drag picked the control point");
        step(&ctx, &mut app, vec![press(false, pos)]);
        step(&ctx, &mut app, vec![]);
        assert!(app.drag.is_none());
        let moved = app.pose[control];
        let was = app.doc.track.positions[0][control];
        let shift = ((moved[0] - was[0]).powi(2) + (moved[1] - was[1]).powi(2) + (moved[2] - was[2]).powi(2)).sqrt();
        assert!(shift > 0.05, "the control moved by {shift}");
        // It moved in the camera-parallel plane: no motion along the view direction.
        let fwd = app.camera.forward();
        let along = (moved[0] - was[0]) * fwd.x as f64 + (moved[1] - was[1]) * fwd.y as f64 + (moved[2] - was[2]) * fwd.z as f64;
        assert!(along.abs() < 1e-3 * shift.max(1.0), "moved {along} along the view");
        let change = before.iter().zip(&app.shown_vertices()).map(|(a, b)| (0..3).map(|d| (a[d] - b[d]).abs()).fold(0.0, f64::max)).fold(0.0, f64::max);
        assert!(change > 0.02, "the mesh moved by at most {change}");
        assert_eq!(app.doc.keys.frames(), vec![0], "auto key on release");
        // The key is kept when leaving and coming back; the saved track has it.
        app.set_frame(3);
        app.set_frame(0);
        app.update_mesh();
        assert_eq!(app.pose[control], moved);
        let dir = std::env::temp_dir().join(format!("sdv-app-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        app.save_path = dir.join("edited.npz").display().to_string();
        app.save_track().unwrap();
        let saved = crate::track::Track::load(&dir.join("edited.npz")).unwrap();
        assert_eq!(saved.positions[0][control], moved);
        assert_eq!(saved.n_frames(), 5);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn orbit_drag_in_view_mode_turns_the_camera_not_the_pose() {
        let mut app = app(3);
        let ctx = egui::Context::default();
        step(&ctx, &mut app, vec![]);
        let (yaw, pose) = (app.camera.yaw, app.pose.clone());
        let c = app.view_rect.center();
        step(&ctx, &mut app, vec![Event::PointerMoved(c)]);
        step(&ctx, &mut app, vec![Event::PointerButton { pos: c, button: PointerButton::Primary, pressed: true, modifiers: Modifiers::NONE }]);
        for i in 1..5 {
            step(&ctx, &mut app, vec![Event::PointerMoved(c + Vec2::new(15.0 * i as f32, 0.0))]);
        }
        assert!((app.camera.yaw - yaw).abs() > 0.1);
        assert_eq!(app.pose, pose);
    }

    #[test]
    fn ik_mode_drags_an_end_effector_and_moves_the_internal_controls() {
        let (gfx, _) = headless::device().unwrap();
        let doc = Document::new(fixture::model(), "bar.model".into(), None, None, Some(fixture::skeleton())).unwrap();
        // The paper's plain DLS keeps the rest bone lengths (the prior's test is below).
        let rig = IkRig::with_method(&doc, sparsedeform::ik::IkMethod::Dls).unwrap();
        let mut app = ViewerApp::new(doc, gfx, Some(rig));
        assert_eq!(app.mode, Mode::Ik);
        let ctx = egui::Context::default();
        step(&ctx, &mut app, vec![]);
        step(&ctx, &mut app, vec![]);
        let before = app.pose.clone();
        let rect = app.view_rect;
        let size = [rect.width(), rect.height()];
        // Only end effectors can be picked: not the internal control 3, yes the tip 4.
        let at = |c: usize| app.camera.project(app.pose[c], size).unwrap().0;
        assert_eq!(app.pick(at(3), size, 3.0), None);
        assert_eq!(app.pick(at(4), size, 3.0), Some(4));
        let start = rect.min + Vec2::new(at(4)[0], at(4)[1]);
        drag_up_left(&ctx, &mut app, start);
        let dist = |a: Vec3, b: Vec3| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
        assert!(dist(app.pose[4], before[4]) > 0.05, "the end effector moved");
        assert!(dist(app.pose[3], before[3]) > 1e-3, "IK moved the internal control 3");
        assert!(dist(app.pose[1], before[1]) < 1e-4, "the other end effector stayed: {}", dist(app.pose[1], before[1]));
        // Bone lengths are kept: control 4 stays as far from 3 as at rest.
        assert!((dist(app.pose[4], app.pose[3]) - dist(before[4], before[3])).abs() < 1e-6);
        assert_eq!(app.doc.keys.frames(), vec![0]);
    }

    /// Presses at `start`, drags up and to the left in six moves, and releases.
    fn drag_up_left(ctx: &egui::Context, app: &mut ViewerApp, start: egui::Pos2) {
        let press = |pressed, pos| Event::PointerButton { pos, button: PointerButton::Primary, pressed, modifiers: Modifiers::NONE };
        step(ctx, app, vec![Event::PointerMoved(start)]);
        step(ctx, app, vec![press(true, start)]);
        let mut pos = start;
        for _ in 0..6 {
            pos += Vec2::new(-4.0, -12.0);
            step(ctx, app, vec![Event::PointerMoved(pos)]);
        }
        step(ctx, app, vec![press(false, pos)]);
        step(ctx, app, vec![]);
    }

    #[test]
    fn ik_mode_with_the_pose_prior_moves_the_dragged_chain_only() {
        let (gfx, _) = headless::device().unwrap();
        let doc = Document::new(fixture::model(), "bar.model".into(), None, None, Some(fixture::skeleton())).unwrap();
        let rig = IkRig::new(&doc).unwrap();
        assert_eq!(rig.method(), sparsedeform::ik::IkMethod::Prior, "the bar model keeps its examples' controls");
        let mut app = ViewerApp::new(doc, gfx, Some(rig));
        let ctx = egui::Context::default();
        step(&ctx, &mut app, vec![]);
        step(&ctx, &mut app, vec![]);
        let before = app.pose.clone();
        let rect = app.view_rect;
        let size = [rect.width(), rect.height()];
        let at = |c: usize| app.camera.project(app.pose[c], size).unwrap().0;
        let start = rect.min + Vec2::new(at(4)[0], at(4)[1]);
        drag_up_left(&ctx, &mut app, start);
        let dist = |a: Vec3, b: Vec3| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
        assert!(dist(app.pose[4], before[4]) > 0.05, "the end effector moved");
        assert!(dist(app.pose[3], before[3]) > 1e-3, "the prior moved the internal control 3");
        assert!(dist(app.pose[1], before[1]) < 1e-4, "the other end effector stayed: {}", dist(app.pose[1], before[1]));
        assert!(app.pose.iter().flatten().all(|x| x.is_finite()));
        assert_eq!(app.doc.keys.frames(), vec![0]);
    }
}
