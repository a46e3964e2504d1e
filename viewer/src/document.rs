//! What the viewer has open: the model, the base track (gaps held), the keyframe edits on it
//! and an optional skeleton; synthesis goes straight to the core crate.

use std::path::{Path, PathBuf};

use sparsedeform::detail_layer::DetailMode;
use sparsedeform::model::Model;
use sparsedeform::rig_frame::RigFrame;
use sparsedeform::Vec3;

use crate::skeleton_file::SkeletonFile;
use crate::track::{Keys, Track};

/// Frames and rate of the still track made when no track is given: room to key a motion.
const STILL_FRAMES: usize = 120;
const STILL_FPS: f64 = 30.0;

/// An open model with its track and edits.
pub struct Document {
    pub model: Model,
    pub model_path: PathBuf,
    /// The base track, #F × #K, every point defined (gaps held from the nearest visible frame).
    pub track: Track,
    pub track_path: Option<PathBuf>,
    /// Keyframe edits over [`Self::track`].
    pub keys: Keys,
    pub skeleton: Option<SkeletonFile>,
    /// #V linear RGB colours by abstract bone (the paper's Fig. 4a); `None` for models without bones.
    pub bone_colors: Option<Vec<[f32; 3]>>,
    /// The same colours on the detailed mesh (#V'), for models with a detail layer.
    pub detailed_bone_colors: Option<Vec<[f32; 3]>>,
}

/// Reads a model file written by `Model.save` (Python) or [`Model::to_bytes`].
pub fn load_model(path: &Path) -> Result<Model, String> {
    let bytes = crate::track::read_regular_file(path, "model file")?;
    Model::from_bytes(&bytes).map_err(|e| format!("{}: not a valid sparsedeform model: {e}", path.display()))
}

impl Document {
    /// Opens a model, optionally a track (`.npz`/`.csv`) and a skeleton (`skeleton.json`).
    pub fn open(model_path: &Path, track_path: Option<&Path>, skeleton_path: Option<&Path>) -> Result<Document, String> {
        let model = load_model(model_path)?;
        let skeleton = skeleton_path.map(|p| SkeletonFile::load(p, model.controls().len())).transpose()?;
        let track = match track_path {
            Some(p) => Some(Track::load(p)?),
            None => None,
        };
        Document::new(model, model_path.to_path_buf(), track, track_path.map(Path::to_path_buf), skeleton)
    }

    /// A document over loaded parts; the track must have one point per model control.
    pub fn new(model: Model, model_path: PathBuf, track: Option<Track>, track_path: Option<PathBuf>, skeleton: Option<SkeletonFile>) -> Result<Document, String> {
        let rest: Vec<Vec3> = model.controls().iter().map(|&c| model.rest()[c]).collect();
        let track = match track {
            Some(mut t) => {
                let source = track_path.as_ref().map_or("track".to_string(), |p| p.display().to_string());
                if t.n_points() != rest.len() {
                    return Err(format!("{source}: the track has {} points per frame, but the model has {} control points", t.n_points(), rest.len()));
                }
                hold_gaps(&mut t, &rest);
                t
            }
            None => Track::constant(&rest, STILL_FRAMES, STILL_FPS),
        };
        let bone_colors = model.face_bone().map(|fb| vertex_bone_colors(model.rest().len(), model.faces(), fb));
        let detailed_bone_colors = match (&bone_colors, model.detailed_faces()) {
            (Some(c), Some(faces)) => Some(spread_colors(c, faces)),
            _ => None,
        };
        Ok(Document { model, model_path, track, track_path, keys: Keys::default(), skeleton, bone_colors, detailed_bone_colors })
    }

    /// Frames in the track, #F ≥ 1.
    pub fn n_frames(&self) -> usize {
        self.track.n_frames()
    }

    /// The edited control positions at `frame` (#K).
    pub fn pose(&self, frame: usize) -> Vec<Vec3> {
        self.keys.pose(frame, &self.track.positions[frame.min(self.n_frames() - 1)])
    }

    /// Sets a key at `frame` so that its pose becomes `pose`.
    pub fn set_key(&mut self, frame: usize, pose: &[Vec3]) {
        let frame = frame.min(self.n_frames() - 1);
        self.keys.set(frame, &self.track.positions[frame], pose);
    }

    /// Whether the model has a fine-scale detail layer to add on top of the bones.
    pub fn has_details(&self) -> bool {
        self.model.has_details()
    }

    /// The mesh for control positions `pose`: the base (#V), or with `details` on a model that
    /// has a detail layer the detailed mesh (#V', faces `model.detailed_faces()`, Eq. 4).
    /// Written into `out` (resized; its old allocation reused), with `base` the detailed
    /// synthesis's scratch for the base mesh; on an error `out` holds no mesh.
    pub fn synthesize_into(&self, pose: &[Vec3], details: bool, out: &mut Vec<Vec3>, base: &mut Vec<Vec3>) -> Result<(), String> {
        let n = self.model.rest().len();
        match self.model.details() {
            Some(layer) if details => {
                out.resize(layer.n_detailed(), [0.0; 3]);
                base.resize(n, [0.0; 3]);
                self.model.synthesize_detailed_into(pose, DetailMode::Predicted, base, out).map(|_| ()).map_err(|e| format!("detailed synthesis failed: {e}"))
            }
            _ => {
                out.resize(n, [0.0; 3]);
                self.model.synthesize_into(pose, out).map(|_| ()).map_err(|e| format!("synthesis failed: {e}"))
            }
        }
    }

    /// The rig frame for control positions `pose` (the GPU path's input): the bones'
    /// transforms and, with `details` on a model that has a detail layer, the predicted
    /// detail mode's weights.
    pub fn rig_frame(&self, pose: &[Vec3], details: bool) -> Result<RigFrame, String> {
        let mode = (details && self.has_details()).then_some(DetailMode::Predicted);
        self.model.rig_frame(pose, mode).map_err(|e| format!("synthesis failed: {e}"))
    }

    /// The edited track: every frame's edited pose, every point visible; fps and labels kept.
    pub fn edited_track(&self) -> Track {
        let positions: Vec<Vec<Vec3>> = (0..self.n_frames()).map(|f| self.pose(f)).collect();
        let k = positions[0].len();
        Track { visible: vec![vec![true; k]; positions.len()], positions, fps: self.track.fps, labels: self.track.labels.clone() }
    }
}

/// Fills every invisible point with its nearest earlier visible position (else the nearest
/// later one, else the rest position) and marks it visible.
fn hold_gaps(track: &mut Track, rest: &[Vec3]) {
    let f = track.n_frames();
    assert_eq!(rest.len(), track.n_points(), "one rest position per track point");
    for (k, &rest_k) in rest.iter().enumerate() {
        let first = (0..f).find(|&i| track.visible[i][k]);
        let mut last = first.map_or(rest_k, |i| track.positions[i][k]);
        for i in 0..f {
            if track.visible[i][k] {
                last = track.positions[i][k];
            } else {
                track.positions[i][k] = last;
                track.visible[i][k] = true;
            }
        }
    }
}

/// Colours of the base vertices (#V) spread to a subdivided mesh over them (`faces`, whose
/// first #V vertices are the base's, as Loop subdivision numbers them): each new vertex takes
/// the colour of a coloured vertex of a face it shares, one ring per pass.
fn spread_colors(base: &[[f32; 3]], faces: &[[usize; 3]]) -> Vec<[f32; 3]> {
    let n = faces.iter().flatten().map(|&v| v + 1).max().unwrap_or(0).max(base.len());
    let mut colors: Vec<Option<[f32; 3]>> = (0..n).map(|v| base.get(v).copied()).collect();
    loop {
        let mut changed = false;
        for f in faces {
            if let Some(c) = f.iter().find_map(|&v| colors[v]) {
                for &v in f {
                    if colors[v].is_none() {
                        colors[v] = Some(c);
                        changed = true;
                    }
                }
            }
        }
        if !changed {
            break;
        }
    }
    colors.into_iter().map(|c| c.unwrap_or([0.5; 3])).collect()
}

/// A colour per vertex: the bone of its first incident face, hues spread by the golden ratio.
fn vertex_bone_colors(n_vertices: usize, faces: &[[usize; 3]], face_bone: &[usize]) -> Vec<[f32; 3]> {
    let mut bone = vec![usize::MAX; n_vertices];
    for (f, tri) in faces.iter().enumerate() {
        for &v in tri {
            if bone[v] == usize::MAX {
                bone[v] = face_bone[f];
            }
        }
    }
    bone.iter().map(|&b| if b == usize::MAX { [0.5; 3] } else { hue((b as f32 * 0.618_034).fract()) }).collect()
}

/// A saturated linear-RGB colour of hue `h` in 0..1.
fn hue(h: f32) -> [f32; 3] {
    let c = |shift: f32| {
        let x = ((h + shift).fract() * 6.0 - 3.0).abs() - 1.0;
        let s = x.clamp(0.0, 1.0);
        (0.15 + 0.7 * s).powf(2.2)
    };
    [c(0.0), c(2.0 / 3.0), c(1.0 / 3.0)]
}

/// The default look of the mesh: a warm light grey (linear RGB).
pub const SKIN: [f32; 3] = [0.62, 0.55, 0.5];
