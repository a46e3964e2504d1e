//! Hostile input for the readers of our formats: the model file, the track CSV and the
//! skeleton file must answer `Ok` or `Err` to any bytes, never panic, and never allocate
//! more than the input can justify.
//!
//! A seeded mutation fuzzer on stable Rust (no `cargo fuzz` needed, so CI runs it): valid
//! files are mutated (bit flips, byte runs, interesting 64-bit values at random offsets,
//! cuts, splices, repeated and dropped chunks) and, for model files, the header's length and
//! checksum are recomputed so that mutations reach the field readers instead of stopping at
//! the checksum. A counting global allocator (this file is its own test binary, so the unit
//! tests keep the system allocator) measures every parse's peak heap use and stops the
//! process, naming the case, at any single request over [`HARD_LIMIT`].
//!
//! `SPARSEDEFORM_FUZZ_ITERATIONS` sets the mutations per reader (default 5000, about a second
//! in release); `SPARSEDEFORM_FUZZ_SEED` the seed (default 1).

use std::alloc::{GlobalAlloc, Layout, System};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use sparsedeform::detail_layer::{DetailMode, DetailOptions, DetailSource};
use sparsedeform::model::{Method, Model, ModelOptions};
use sparsedeform::model_format::checksum;
use sparsedeform::skeleton_format::SkeletonFile;
use sparsedeform::taubin_smoothing::TaubinOptions;
use sparsedeform::track_format::Track;
use sparsedeform::{Error, Vec3};

/// No single allocation may exceed this while parsing (1 GiB): the process stops instead.
const HARD_LIMIT: usize = 1 << 30;

struct Counting;

static CURRENT: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
/// The case being parsed (its iteration), printed if an allocation is refused.
static CASE: AtomicUsize = AtomicUsize::new(usize::MAX);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        self.count(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        self.count(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        CURRENT.fetch_sub(layout.size(), Ordering::Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > layout.size() {
            self.count(new_size - layout.size());
        } else {
            CURRENT.fetch_sub(layout.size() - new_size, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

impl Counting {
    fn count(&self, size: usize) {
        if size > HARD_LIMIT {
            // No allocation here: print with a fixed buffer and stop.
            let case = CASE.load(Ordering::Relaxed);
            eprintln!("hostile_input: case {case} asked for {size} bytes at once; stopping");
            std::process::abort();
        }
        let now = CURRENT.fetch_add(size, Ordering::Relaxed) + size;
        PEAK.fetch_max(now, Ordering::Relaxed);
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// The tests share the allocator's counters, so they run one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

/// SplitMix64: a seeded, dependency-free generator.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e3779b97f4a7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58476d1ce4e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d049bb133111eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn env(name: &str, default: u64) -> u64 {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

const INTERESTING: [u64; 12] = [0, 1, 2, 3, 7, 255, 0xffff, 1 << 31, 1 << 32, 1 << 62, 1 << 63, u64::MAX];

/// One random mutation of `bytes`; `tokens` are text fragments to splice in.
fn mutate(rng: &mut Rng, bytes: &[u8], tokens: &[&[u8]]) -> Vec<u8> {
    let mut b = bytes.to_vec();
    let rounds = 1 + rng.below(3);
    for _ in 0..rounds {
        let n = b.len().max(1);
        match rng.below(9) {
            0 => {
                let i = rng.below(n);
                if let Some(x) = b.get_mut(i) {
                    *x ^= 1 << rng.below(8);
                }
            }
            1 => {
                let i = rng.below(n);
                if let Some(x) = b.get_mut(i) {
                    *x = rng.next() as u8;
                }
            }
            2 | 3 => {
                // A count, length or index field: an interesting or random 64-bit value.
                let v = if rng.below(2) == 0 { INTERESTING[rng.below(INTERESTING.len())] } else { rng.next() >> rng.below(64) };
                let i = rng.below(n.saturating_sub(8).max(1));
                for (k, byte) in v.to_le_bytes().iter().enumerate() {
                    if let Some(x) = b.get_mut(i + k) {
                        *x = *byte;
                    }
                }
            }
            4 => b.truncate(rng.below(n)),
            5 => {
                let (i, len) = (rng.below(n), rng.below(64));
                let end = (i + len).min(b.len());
                if i < end {
                    b.drain(i..end);
                }
            }
            6 => {
                let (i, len) = (rng.below(n), 1 + rng.below(64));
                let end = (i + len).min(b.len());
                if i < end {
                    let chunk = b[i..end].to_vec();
                    b.splice(i..i, chunk.iter().copied());
                }
            }
            _ => {
                if !tokens.is_empty() {
                    let t = tokens[rng.below(tokens.len())];
                    let i = rng.below(n).min(b.len());
                    let cut = rng.below(8).min(b.len() - i);
                    b.splice(i..i + cut, t.iter().copied());
                }
            }
        }
    }
    b
}

/// Rewrites a model file's header length and checksum to match its (mutated) payload.
fn reseal(b: &mut [u8]) {
    if b.len() >= 28 && b.starts_with(b"SPDFMODL") {
        let len = (b.len() - 28) as u64;
        b[12..20].copy_from_slice(&len.to_le_bytes());
        let sum = checksum(&b[28..]);
        b[20..28].copy_from_slice(&sum.to_le_bytes());
    }
}

/// Runs `parse` on `input` as case `case`: a panic or a peak above `budget` bytes fails.
fn check<T>(case: usize, input: &[u8], budget: usize, parse: impl FnOnce(&[u8]) -> Result<T, Error>) -> Option<Error> {
    CASE.store(case, Ordering::Relaxed);
    let base = CURRENT.load(Ordering::Relaxed);
    PEAK.store(base, Ordering::Relaxed);
    let got = catch_unwind(AssertUnwindSafe(|| parse(input).err()));
    let peak = PEAK.load(Ordering::Relaxed).saturating_sub(base);
    CASE.store(usize::MAX, Ordering::Relaxed);
    let head: String = String::from_utf8_lossy(&input[..input.len().min(120)]).into_owned();
    match got {
        Err(_) => panic!("case {case}: the reader panicked on {} bytes starting {head:?}", input.len()),
        Ok(e) => {
            assert!(peak <= budget, "case {case}: {peak} bytes allocated for {} input bytes (budget {budget})", input.len());
            e
        }
    }
}

/// A bar of `rings` square rings along x, bent by `angle` about z at its middle, and its
/// triangles (closed by caps).
fn bar(rings: usize, angle: f64, dx: f64) -> (Vec<Vec3>, Vec<[usize; 3]>) {
    let mut v = Vec::new();
    for i in 0..rings {
        let x = i as f64 / (rings - 1) as f64 * 2.0 - 1.0;
        let a = if x > 0.0 { angle } else { 0.0 };
        for (y, z) in [(-0.1, -0.1), (0.1, -0.1), (0.1, 0.1), (-0.1, 0.1)] {
            let (c, s) = (a.cos(), a.sin());
            let px = x.max(0.0);
            v.push([dx + x.min(0.0) + c * px - s * y, s * px + c * y, z]);
        }
    }
    let mut f = Vec::new();
    for i in 0..rings - 1 {
        for k in 0..4 {
            let (a, b) = (4 * i + k, 4 * i + (k + 1) % 4);
            f.push([a, b, b + 4]);
            f.push([a, b + 4, a + 4]);
        }
    }
    let l = 4 * (rings - 1);
    f.extend([[0, 2, 1], [0, 3, 2], [l, l + 1, l + 2], [l, l + 2, l + 3]]);
    (v, f)
}

fn training() -> (Vec<Vec<Vec3>>, Vec<[usize; 3]>, Vec<usize>) {
    let rings = 9;
    let examples = [0.0, 0.5, 1.0, -0.6].iter().map(|&a| bar(rings, a, 0.0).0).collect();
    (examples, bar(rings, 0.0, 0.0).1, vec![0, 2, 4 * 4, 4 * (rings - 1), 4 * (rings - 1) + 2])
}

/// Valid model files of every kind of section: bone methods (with stretch and translation
/// prior), both vertex baselines, and a model with a smooth detail layer.
fn model_seeds() -> Vec<Vec<u8>> {
    let (ex, f, c) = training();
    let options = |method| ModelOptions { method, n_bones: Some(3), kc: 3, kp: 3, ..Default::default() };
    let mut seeds: Vec<Vec<u8>> = [Method::Local, Method::GeometryStretch, Method::Rbf, Method::Ridge]
        .iter()
        .map(|&m| Model::fit(&ex, &f, &c, 0, &options(m)).unwrap().to_bytes())
        .collect();
    let smooth = DetailSource::Smooth(TaubinOptions::default());
    let detailed = Model::fit_detailed(&ex, &f, &c, 0, &options(Method::Local), &smooth, &DetailOptions::default()).unwrap();
    seeds.push(detailed.to_bytes());
    seeds
}

/// The byte offset of the first field tagged `tag` after the header.
fn field(bytes: &[u8], tag: &[u8; 4]) -> usize {
    28 + bytes[28..].windows(4).position(|w| w == tag).expect("tag present")
}

#[test]
fn model_files_never_panic_or_overallocate() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let seeds = model_seeds();
    for s in &seeds {
        Model::from_bytes(s).unwrap();
    }
    let iterations = env("SPARSEDEFORM_FUZZ_ITERATIONS", 5000) as usize;
    let mut rng = Rng(env("SPARSEDEFORM_FUZZ_SEED", 1));
    let mut errors = 0;
    for case in 0..iterations {
        let seed = &seeds[case % seeds.len()];
        let mut input = mutate(&mut rng, seed, &[]);
        if rng.below(8) != 0 {
            reseal(&mut input);
        }
        // A model may hold a few times its file size once loaded (its Poisson factor).
        let budget = (1 << 26) + 64 * input.len();
        errors += check(case, &input, budget, |b| {
            let m = Model::from_bytes(b)?;
            // Whatever loads must synthesise a finite mesh or say why not.
            let c: Vec<Vec3> = m.controls().iter().map(|&i| m.rest()[i]).collect();
            m.synthesize(&c)?;
            if m.has_details() {
                m.synthesize_detailed(&c, DetailMode::Predicted)?;
            }
            Ok(())
        })
        .is_some() as usize;
    }
    // The mutations must mostly fail, or they are not reaching anything.
    assert!(errors * 2 > iterations, "only {errors} of {iterations} mutated model files were refused");
}

#[test]
fn crafted_weight_counts_that_wrap_are_refused() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let good = &model_seeds()[0];
    // Two counts raised by 2^63 each: their sum wraps around to the true total.
    let mut bad = good.clone();
    let at = field(&bad, b"WCNT") + 4 + 8;
    for k in 0..2 {
        let p = at + 8 * k;
        let c = u64::from_le_bytes(bad[p..p + 8].try_into().unwrap()).wrapping_add(1 << 63);
        bad[p..p + 8].copy_from_slice(&c.to_le_bytes());
    }
    reseal(&mut bad);
    let e = check(0, &bad, 1 << 26, Model::from_bytes).expect("refused");
    assert!(e.to_string().contains("skinning weights"), "{e}");
}

#[test]
fn a_model_whose_synthesis_overflows_raises_instead_of_returning_nan() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // The ridge baseline's stored examples all set to 1e308: finite, so the file loads, but
    // any pose away from the examples blends them past the largest float.
    let ridge = &model_seeds()[3];
    let mut bad = ridge.clone();
    let start = field(&bad, b"VEXM") + 4;
    let n = u64::from_le_bytes(bad[start..start + 8].try_into().unwrap()) as usize;
    for i in 0..n {
        let q = start + 8 + 8 * i;
        bad[q..q + 8].copy_from_slice(&1e308f64.to_le_bytes());
    }
    reseal(&mut bad);
    let m = Model::from_bytes(&bad).unwrap();
    let c: Vec<Vec3> = m.controls().iter().map(|&i| m.rest()[i].map(|x| 50.0 * x)).collect();
    let e = m.synthesize(&c).unwrap_err();
    assert!(matches!(e, Error::Numerical(_)) && e.to_string().contains("non-finite vertex"), "{e}");
}

#[test]
fn a_piece_without_controls_is_refused_at_training() {
    let (ex, f, c) = training();
    // A second, separate bar beside the first, with no control point on it.
    let (far, far_faces) = bar(9, 0.0, 5.0);
    let nv = ex[0].len();
    let examples: Vec<Vec<Vec3>> = ex.iter().map(|e| [e.clone(), far.clone()].concat()).collect();
    let faces: Vec<[usize; 3]> = f.iter().copied().chain(far_faces.iter().map(|t| t.map(|i| i + nv))).collect();
    for method in [Method::Local, Method::Rbf] {
        let options = ModelOptions { method, n_bones: Some(3), kc: 3, kp: 3, ..Default::default() };
        let e = Model::fit(&examples, &faces, &c, 0, &options).err().expect("refused").to_string();
        assert!(e.contains(&format!("piece 1 ({nv} vertices, e.g. vertex {nv}) has no control point")), "{e}");
        let mut with = c.clone();
        with.push(nv + 3);
        Model::fit(&examples, &faces, &with, 0, &options).unwrap();
    }
}

const TRACK: &str = "# sparsedeform track: one row per visible point per frame\n# fps=24.0 points=3 frames=4\n# labels=[\"a\", \"b\", \"tip\"]\nframe,point,x,y,z\n0,0,0.0,0.0,-0.0\n0,1,0.1,0.3333333333333333,0.0\n1,2,0.1,0.6666666666666666,-3e-7\n3,0,0.30000000000000004,0.0,-0.0\n";

#[test]
fn track_csv_never_panics_or_overallocates() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    Track::from_csv(TRACK.as_bytes()).unwrap();
    let tokens: &[&[u8]] = &[
        b"15000000", b"1e308", b"-1", b"7.5", b"nan", b"inf", b"99999999999999999999", b"18446744073709551615", b",", b"\n", b"#",
        b"# fps=30 points=4000 frames=4000\n", b"frames=", b"points=", b"labels=[", b"\xef\xbb\xbf", b"\xff", b"\"", b"[[[[[[[[",
    ];
    let iterations = env("SPARSEDEFORM_FUZZ_ITERATIONS", 5000) as usize;
    let mut rng = Rng(env("SPARSEDEFORM_FUZZ_SEED", 1) ^ 0x7472);
    for case in 0..2 * iterations {
        let input = mutate(&mut rng, TRACK.as_bytes(), tokens);
        // MIN_CLAIM slots of 25 bytes, or what the rows give, plus the text itself.
        let budget = 40 * sparsedeform::track_format::MIN_CLAIM + 1000 * input.len();
        check(case, &input, budget, Track::from_csv);
    }
    // The issue's 62-byte file claiming 15 million frames: refused, small.
    let claim = b"# fps=30 points=1 frames=15000000\nframe,point,x,y,z\n0,0,1,2,3\n";
    let e = check(0, claim, 1 << 20, Track::from_csv).expect("refused");
    assert!(e.to_string().contains("claims 15000000 frames"), "{e}");
}

const SKELETON: &str = r#"{"format": "sparsedeform-skeleton", "version": 1, "labels": ["a", "b", "c"],
  "joints": [{"name": "root", "control": 0, "parent": null, "type": "ball"},
             {"name": "b", "control": 1, "parent": 0, "type": "ball"},
             {"name": "c", "control": 2, "parent": 1, "type": "ball"}],
  "end_effectors": [0, 2]}"#;

#[test]
fn skeleton_files_never_panic_or_overallocate() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    SkeletonFile::from_json(SKELETON.as_bytes()).unwrap();
    let tokens: &[&[u8]] = &[
        b"18446744073709551616", b"-1", b"2.5", b"true", b"null", b"\"hinge\"", b"[", b"{", b"]", b"}", b",", b"\"version\": 2",
        b"[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[",
        b"1e99999", b"\"\\u0000\"",
    ];
    let iterations = env("SPARSEDEFORM_FUZZ_ITERATIONS", 5000) as usize;
    let mut rng = Rng(env("SPARSEDEFORM_FUZZ_SEED", 1) ^ 0x736b);
    for case in 0..2 * iterations {
        let input = mutate(&mut rng, SKELETON.as_bytes(), tokens);
        check(case, &input, (1 << 20) + 100 * input.len(), |b| {
            let s = SkeletonFile::from_json(b)?;
            s.check_controls(3)?;
            let rest = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]];
            sparsedeform::ik::Skeleton::new(s.joints, s.end_effectors, &rest).map(|_| ())
        });
    }
}
