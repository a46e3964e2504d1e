//! Control-point tracks in the project's track format (`python/sparsedeform/formats.py`):
//! `.npz` with `tracks` (F × K × 3), `visible` (F × K bool), `fps` and optional `labels`, or
//! CSV `frame,point,x,y,z` after a `# fps=… points=… frames=…` line. Writes are atomic.
//!
//! Parsing the CSV and validating either form is the core's (`sparsedeform::track_format`),
//! the definition Python uses too. The `.npz` reader reads only the four arrays it needs,
//! each bounded: its declared size must be plausible for its compressed size and hold what
//! its npy header claims before anything of the claimed size is allocated.

use std::collections::BTreeMap;
use std::fs;
use std::io::{Cursor, Read, Write};
use std::path::{Path, PathBuf};

use npyz::WriterBuilder;
use sparsedeform::track_format::Track as CoreTrack;
use sparsedeform::Vec3;

/// An archive member may decompress to at most this many times its compressed size once
/// it is over [`NPZ_SMALL`] bytes (as in `formats.py`): real data compress 1–10 times.
const NPZ_MAX_RATIO: u64 = 200;
const NPZ_SMALL: u64 = 64 << 20;

/// A track: #F frames of #K control-point positions.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    /// F × K positions; anything (NaN) where not visible.
    pub positions: Vec<Vec<Vec3>>,
    /// F × K visibility.
    pub visible: Vec<Vec<bool>>,
    /// Frames per second, > 0.
    pub fps: f64,
    /// K labels, if the file has them.
    pub labels: Option<Vec<String>>,
}

impl Track {
    /// A track of `n_frames` copies of one pose, all visible.
    pub fn constant(pose: &[Vec3], n_frames: usize, fps: f64) -> Track {
        Track { positions: vec![pose.to_vec(); n_frames], visible: vec![vec![true; pose.len()]; n_frames], fps, labels: None }
    }

    /// Frames, #F.
    pub fn n_frames(&self) -> usize {
        self.positions.len()
    }

    /// Points per frame, #K.
    pub fn n_points(&self) -> usize {
        self.positions.first().map_or(0, Vec::len)
    }

    /// Checks shapes, fps and that every visible point is finite (the core's
    /// [`CoreTrack::validate`]); `source` names the file.
    pub fn validate(&self, source: &str) -> Result<(), String> {
        let k = self.n_points();
        for (f, (p, v)) in self.positions.iter().zip(&self.visible).enumerate() {
            if p.len() != k || v.len() != k {
                return Err(format!("{source}: frame {f} has {} points, expected {k}", p.len()));
            }
        }
        if self.visible.len() != self.positions.len() {
            return Err(format!("{source}: visible has {} frames, positions {}", self.visible.len(), self.positions.len()));
        }
        let core = CoreTrack {
            n_frames: self.n_frames(),
            n_points: k,
            positions: self.positions.concat(),
            visible: self.visible.concat(),
            fps: self.fps,
            labels: self.labels.clone(),
        };
        core.validate().map_err(|e| format!("{source}: {e}"))
    }

    /// The viewer's frame-by-frame layout of a core track.
    fn from_core(t: CoreTrack) -> Track {
        let k = t.n_points;
        let positions = t.positions.chunks_exact(k).map(<[Vec3]>::to_vec).collect();
        let visible = t.visible.chunks_exact(k).map(<[bool]>::to_vec).collect();
        Track { positions, visible, fps: t.fps, labels: t.labels }
    }

    /// Reads `.npz` or `.csv` by extension.
    pub fn load(path: &Path) -> Result<Track, String> {
        let source = path.display().to_string();
        let track = match extension(path).as_str() {
            "npz" => read_npz(path)?,
            "csv" => read_csv(path)?,
            other => return Err(format!("{source}: unknown track extension {other:?} (expected .npz or .csv)")),
        };
        track.validate(&source)?;
        Ok(track)
    }

    /// Writes `.npz` or `.csv` by extension, atomically (a temporary file renamed into place).
    pub fn save(&self, path: &Path) -> Result<(), String> {
        let source = path.display().to_string();
        self.validate(&source)?;
        let bytes = match extension(path).as_str() {
            "npz" => self.npz_bytes().map_err(|e| format!("{source}: cannot encode the track ({e})"))?,
            "csv" => self.csv_text().into_bytes(),
            other => return Err(format!("{source}: unknown track extension {other:?} (expected .npz or .csv)")),
        };
        atomic_write(path, &bytes)
    }

    fn npz_bytes(&self) -> std::io::Result<Vec<u8>> {
        let (f, k) = (self.n_frames() as u64, self.n_points() as u64);
        let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
        let options = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated).compression_level(Some(1));
        let flat: Vec<f64> = self.positions.iter().flatten().flatten().copied().collect();
        zip.start_file("tracks.npy", options)?;
        zip.write_all(&npy(&flat, &[f, k, 3])?)?;
        let visible: Vec<bool> = self.visible.iter().flatten().copied().collect();
        zip.start_file("visible.npy", options)?;
        zip.write_all(&npy(&visible, &[f, k])?)?;
        zip.start_file("fps.npy", options)?;
        zip.write_all(&npy(&[self.fps], &[])?)?;
        if let Some(labels) = &self.labels {
            let width = labels.iter().map(|l| l.chars().count()).max().unwrap_or(1).max(1);
            let dtype = npyz::DType::Plain(format!("<U{width}").parse().expect("a valid numpy type string"));
            let mut out = Vec::new();
            let mut w = npyz::WriteOptions::new().dtype(dtype).shape(&[k]).writer(&mut out).begin_nd()?;
            for l in labels {
                w.push(l.as_str())?;
            }
            w.finish()?;
            zip.start_file("labels.npy", options)?;
            zip.write_all(&out)?;
        }
        Ok(zip.finish()?.into_inner())
    }

    fn csv_text(&self) -> String {
        let mut s = String::from("# sparsedeform track: one row per visible point per frame\n");
        s += &format!("# fps={:?} points={} frames={}\n", self.fps, self.n_points(), self.n_frames());
        if let Some(labels) = &self.labels {
            s += &format!("# labels={}\n", serde_json::to_string(labels).expect("strings serialise"));
        }
        s += "frame,point,x,y,z\n";
        for (f, (p, v)) in self.positions.iter().zip(&self.visible).enumerate() {
            for (i, q) in p.iter().enumerate().filter(|(i, _)| v[*i]) {
                // `{:?}` of f64 is the shortest exact form, like Python's repr.
                s += &format!("{f},{i},{:?},{:?},{:?}\n", q[0], q[1], q[2]);
            }
        }
        s
    }
}

fn extension(path: &Path) -> String {
    path.extension().map(|e| e.to_string_lossy().to_lowercase()).unwrap_or_default()
}

fn npy<T: npyz::AutoSerialize + Clone>(data: &[T], shape: &[u64]) -> std::io::Result<Vec<u8>> {
    let mut out = Vec::new();
    let mut w = npyz::WriteOptions::new().default_dtype().shape(shape).writer(&mut out).begin_nd()?;
    w.extend(data.iter().cloned())?;
    w.finish()?;
    Ok(out)
}

/// The bytes of the regular file `path` (a FIFO or a device is refused before it is opened:
/// reading a FIFO would block the viewer until another process writes to it).
pub fn read_regular_file(path: &Path, what: &str) -> Result<Vec<u8>, String> {
    let source = path.display();
    let meta = fs::metadata(path).map_err(|e| format!("{source}: cannot read the {what} ({e})"))?;
    if !meta.is_file() {
        return Err(format!("{source}: not a regular file, not a {what}"));
    }
    fs::read(path).map_err(|e| format!("{source}: cannot read the {what} ({e})"))
}

/// Writes `bytes` to a temporary file beside `path`, then renames it over `path`.
pub fn atomic_write(path: &Path, bytes: &[u8]) -> Result<(), String> {
    let name = path.file_name().ok_or_else(|| format!("{}: not a file path", path.display()))?;
    let mut temp = PathBuf::from(path);
    temp.set_file_name(format!(".{}.{}.tmp", name.to_string_lossy(), std::process::id()));
    let result = fs::write(&temp, bytes).and_then(|_| fs::rename(&temp, path));
    if let Err(e) = result {
        let _ = fs::remove_file(&temp);
        return Err(format!("cannot write {}: {e}", path.display()));
    }
    Ok(())
}

/// The arrays `wanted` of an `.npz` (each as its npy bytes), by name without `.npy`; other
/// members are never decompressed. Also the names of all members, for messages.
fn npz_members(path: &Path, wanted: &[&str]) -> Result<(BTreeMap<String, Vec<u8>>, Vec<String>), String> {
    let source = path.display();
    let file = Cursor::new(read_regular_file(path, "track file")?);
    let mut zip = zip::ZipArchive::new(file).map_err(|e| format!("{source}: not an .npz archive ({e})"))?;
    let mut out = BTreeMap::new();
    let mut names = Vec::new();
    for i in 0..zip.len() {
        let member = zip.by_index(i).map_err(|e| format!("{source}: cannot read member {i} ({e})"))?;
        let name = member.name().map_err(|e| format!("{source}: bad member name ({e})"))?.trim_end_matches(".npy").to_string();
        names.push(name.clone());
        if !wanted.contains(&name.as_str()) {
            continue;
        }
        let (size, packed) = (member.size(), member.compressed_size());
        if size > NPZ_SMALL && size > NPZ_MAX_RATIO * packed.max(1) {
            return Err(format!("{source}: array {name:?} would decompress from {packed} to {size} bytes (over {NPZ_MAX_RATIO} times): refused as a likely zip bomb"));
        }
        // Never more than the declared size, whatever the stream holds.
        let mut bytes = Vec::new();
        member.take(size).read_to_end(&mut bytes).map_err(|e| format!("{source}: cannot read array {name:?} ({e})"))?;
        out.insert(name, bytes);
    }
    Ok((out, names))
}

/// An npy array as f64 values and its shape (float64, float32 or integer data).
fn npy_f64(bytes: &[u8], what: &str) -> Result<(Vec<f64>, Vec<u64>), String> {
    let read = || npyz::NpyFile::new(bytes).map_err(|e| format!("{what}: not an npy array ({e})"));
    let shape = read()?.shape().to_vec();
    let descr = read()?.dtype().descr();
    // The claimed shape must fit in the bytes present before npyz allocates for it.
    let item = match descr.trim_matches('\'').get(1..).unwrap_or("") {
        "f8" | "i8" => 8,
        "f4" | "i4" => 4,
        _ => 1,
    };
    let claim = shape.iter().try_fold(item, |n: u64, &d| n.checked_mul(d));
    if claim.is_none_or(|c| c > bytes.len() as u64) {
        return Err(format!("{what}: its header claims shape {shape:?}, more than the {} bytes it holds", bytes.len()));
    }
    // e.g. `'<f8'` (a Python literal); the byte order is npyz's business
    let data = match descr.trim_matches('\'').get(1..).unwrap_or("") {
        "f8" => read()?.into_vec::<f64>().map_err(|e| e.to_string())?,
        "f4" => read()?.into_vec::<f32>().map_err(|e| e.to_string())?.into_iter().map(f64::from).collect(),
        "i8" => read()?.into_vec::<i64>().map_err(|e| e.to_string())?.into_iter().map(|x| x as f64).collect(),
        "i4" => read()?.into_vec::<i32>().map_err(|e| e.to_string())?.into_iter().map(f64::from).collect(),
        "b1" => read()?.into_vec::<bool>().map_err(|e| e.to_string())?.into_iter().map(|b| b as u8 as f64).collect(),
        _ => return Err(format!("{what}: unsupported dtype {descr}")),
    };
    Ok((data, shape))
}

fn read_npz(path: &Path) -> Result<Track, String> {
    let source = path.display().to_string();
    let (members, names) = npz_members(path, &["tracks", "visible", "fps", "labels"])?;
    let get = |name: &str| members.get(name).ok_or_else(|| format!("{source}: missing array {name:?} (found {})", names.join(", ")));
    let (tracks, shape) = npy_f64(get("tracks")?, &format!("{source}: tracks"))?;
    let [f, k, 3] = shape[..] else {
        return Err(format!("{source}: tracks must be frames × points × 3, got shape {shape:?}"));
    };
    let (f, k) = (f as usize, k as usize);
    if f == 0 || k == 0 {
        // (Also keeps `3 * k` below from overflowing for an empty array of absurd width.)
        return Err(format!("{source}: the track holds no frames or no points (tracks of shape {shape:?})"));
    }
    let (visible, vshape) = npy_f64(get("visible")?, &format!("{source}: visible"))?;
    if vshape != [f as u64, k as u64] {
        return Err(format!("{source}: visible has shape {vshape:?}, expected [{f}, {k}]"));
    }
    let (fps, _) = npy_f64(get("fps")?, &format!("{source}: fps"))?;
    let [fps] = fps[..] else {
        return Err(format!("{source}: fps must be a single number"));
    };
    let labels = match members.get("labels") {
        Some(bytes) => {
            let n = npyz::NpyFile::new(&bytes[..]).map_err(|e| format!("{source}: labels are not strings ({e})"))?;
            if n.shape().iter().try_fold(1u64, |a, &d| a.checked_mul(d)).is_none_or(|c| c > bytes.len() as u64) {
                return Err(format!("{source}: labels: its header claims shape {:?}, more than the file holds", n.shape()));
            }
            Some(n.into_vec::<String>().map_err(|e| format!("{source}: labels are not strings ({e})"))?)
        }
        None => None,
    };
    let positions = tracks.chunks_exact(3 * k.max(1)).map(|row| row.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()).collect();
    let visible = visible.chunks_exact(k.max(1)).map(|row| row.iter().map(|&v| v != 0.0).collect()).collect();
    Ok(Track { positions, visible, fps, labels })
}

fn read_csv(path: &Path) -> Result<Track, String> {
    let source = path.display();
    let bytes = read_regular_file(path, "track file")?;
    CoreTrack::from_csv(&bytes).map(Track::from_core).map_err(|e| format!("{source}: {e}"))
}

/// Keyframe edits over a base track (paper §8): each key stores, at one frame, the offset of
/// every control point from the base track; between keys the offsets are interpolated
/// linearly and outside them held, so editing one frame bends the motion around it.
#[derive(Debug, Clone, Default)]
pub struct Keys {
    /// frame → #K offsets from the base pose.
    offsets: BTreeMap<usize, Vec<Vec3>>,
}

impl Keys {
    /// Key frames in order.
    pub fn frames(&self) -> Vec<usize> {
        self.offsets.keys().copied().collect()
    }

    /// Whether `frame` is a key.
    pub fn contains(&self, frame: usize) -> bool {
        self.offsets.contains_key(&frame)
    }

    /// Sets a key at `frame` so that the edited pose there is `pose`.
    pub fn set(&mut self, frame: usize, base: &[Vec3], pose: &[Vec3]) {
        self.offsets.insert(frame, base.iter().zip(pose).map(|(b, p)| [p[0] - b[0], p[1] - b[1], p[2] - b[2]]).collect());
    }

    /// Removes the key at `frame`, if any.
    pub fn remove(&mut self, frame: usize) {
        self.offsets.remove(&frame);
    }

    /// The edited pose at `frame`: `base` plus the interpolated offsets.
    pub fn pose(&self, frame: usize, base: &[Vec3]) -> Vec<Vec3> {
        let before = self.offsets.range(..=frame).next_back();
        let after = self.offsets.range(frame..).next();
        let offset = |i: usize| -> Vec3 {
            match (before, after) {
                (None, None) => [0.0; 3],
                (Some((_, o)), None) | (None, Some((_, o))) => o[i],
                (Some((&fa, a)), Some((&fb, b))) => {
                    let t = if fb == fa { 0.0 } else { (frame - fa) as f64 / (fb - fa) as f64 };
                    [0, 1, 2].map(|d| a[i][d] + t * (b[i][d] - a[i][d]))
                }
            }
        };
        base.iter().enumerate().map(|(i, b)| {
            let o = offset(i);
            [b[0] + o[0], b[1] + o[1], b[2] + o[2]]
        }).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Track {
        let positions = (0..4).map(|f| (0..3).map(|k| [f as f64 * 0.1, k as f64 / 3.0, -1.5e-7 * (f * k) as f64]).collect()).collect();
        let mut visible = vec![vec![true; 3]; 4];
        visible[2][1] = false;
        let mut t = Track { positions, visible, fps: 24.0, labels: Some(vec!["a".into(), "bé".into(), "tip".into()]) };
        t.positions[2][1] = [f64::NAN; 3];
        t
    }

    fn same(a: &Track, b: &Track) {
        assert_eq!(a.visible, b.visible);
        assert_eq!(a.fps, b.fps);
        assert_eq!(a.labels, b.labels);
        for (pa, pb) in a.positions.iter().flatten().zip(b.positions.iter().flatten()) {
            assert!(pa == pb || pa[0].is_nan() && pb[0].is_nan(), "{pa:?} vs {pb:?}");
        }
    }

    #[test]
    fn npz_and_csv_round_trips_are_exact() {
        let dir = std::env::temp_dir().join(format!("sdv-track-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        for name in ["t.npz", "t.csv"] {
            let path = dir.join(name);
            sample().save(&path).unwrap();
            same(&Track::load(&path).unwrap(), &sample());
        }
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_files_are_errors() {
        let dir = std::env::temp_dir().join(format!("sdv-track-bad-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let junk = dir.join("junk.npz");
        fs::write(&junk, b"not a zip").unwrap();
        assert!(Track::load(&junk).unwrap_err().contains("not an .npz"));
        let csv = dir.join("bad.csv");
        fs::write(&csv, "# fps=30 points=2 frames=1\nframe,point,x,y,z\n0,5,1,2,3\n").unwrap();
        assert!(Track::load(&csv).unwrap_err().contains("out of range"));
        assert!(Track::load(&dir.join("t.txt")).unwrap_err().contains("unknown track extension"));
        fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn keys_interpolate_offsets_and_hold_outside() {
        let base = vec![[0.0, 0.0, 0.0]];
        let mut keys = Keys::default();
        assert_eq!(keys.pose(3, &base), base);
        keys.set(2, &base, &[[1.0, 0.0, 0.0]]);
        keys.set(6, &base, &[[3.0, 0.0, 0.0]]);
        assert_eq!(keys.pose(0, &base), vec![[1.0, 0.0, 0.0]]);
        assert_eq!(keys.pose(4, &base), vec![[2.0, 0.0, 0.0]]);
        assert_eq!(keys.pose(9, &base), vec![[3.0, 0.0, 0.0]]);
        keys.remove(6);
        assert_eq!(keys.frames(), vec![2]);
    }
}
