//! Times the per-frame synthesis of a saved model (development aid):
//! `cargo run --release -p sparsedeform --example frame_timing -- MODEL POSES.f64 [ROUNDS] [REF_OUT]`.
//! POSES: raw little-endian f64, frames × K × 3. With REF_OUT: writes the detailed meshes
//! there when it does not exist, else compares with it (largest difference over the bbox).
//! `FT_GAP_MS`: an idle gap before each timed frame (default 0).
use sparsedeform::model::Model;
use sparsedeform::detail_layer::DetailMode;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let model = Model::from_bytes(&std::fs::read(&args[1]).unwrap()).unwrap();
    let raw = std::fs::read(&args[2]).unwrap();
    let flat: Vec<f64> = raw.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
    let k = model.controls().len();
    let poses: Vec<Vec<[f64; 3]>> = flat.chunks_exact(3 * k).map(|p| p.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()).collect();
    if let Ok(n) = std::env::var("CG_FRAMES") {
        // For callgrind: n detailed frames, nothing else (per frame: the difference of two n).
        let base = std::env::var("CG_BASE").is_ok();
        for p in poses.iter().cycle().take(n.parse().unwrap()) {
            if base {
                model.synthesize_timed(p).unwrap();
            } else {
                model.synthesize_detailed_timed(p, DetailMode::Predicted).unwrap();
            }
        }
        return;
    }
    let rounds: usize = args.get(3).map_or(5, |s| s.parse().unwrap());
    // FT_GAP_MS: an idle gap before each timed frame, as an application's own per-frame work
    // leaves one (the worker threads fall asleep and the frame's first parallel stage wakes them).
    let gap = std::time::Duration::from_secs_f64(std::env::var("FT_GAP_MS").map_or(0.0, |s| s.parse::<f64>().unwrap()) * 1e-3);
    let mut st: Vec<Vec<f64>> = vec![Vec::new(); 7];
    let mut bt: Vec<Vec<f64>> = vec![Vec::new(); 4];
    let mut outs = Vec::new();
    for r in 0..rounds {
        for p in &poses {
            std::thread::sleep(gap);
            let t = Instant::now();
            let (_, d, times) = model.synthesize_detailed_timed(p, DetailMode::Predicted).unwrap();
            let wall = t.elapsed().as_secs_f64();
            let s = [times.base.rotations, times.base.translations, times.base.skinning, times.detail.subdivide, times.detail.normals_and_displace];
            for (i, x) in s.iter().enumerate() {
                st[i].push(x * 1e3);
            }
            st[5].push(s.iter().sum::<f64>() * 1e3);
            st[6].push(wall * 1e3);
            if r == 0 {
                outs.push(d);
            }
            std::thread::sleep(gap);
            let t = Instant::now();
            let (_, times) = model.synthesize_timed(p).unwrap();
            let wall = t.elapsed().as_secs_f64();
            bt[0].push(times.rotations * 1e3);
            bt[1].push(times.translations * 1e3);
            bt[2].push(times.skinning * 1e3);
            bt[3].push(wall * 1e3);
        }
    }
    let names = ["rotations", "translations", "skinning", "subdivide", "normals_displace", "total", "wall"];
    print!("detailed:");
    for (n, v) in names.iter().zip(st) {
        print!(" {n} {:.3}", median(v));
    }
    println!();
    print!("base:");
    for (n, v) in ["rotations", "translations", "skinning", "wall"].iter().zip(bt) {
        print!(" {n} {:.3}", median(v));
    }
    println!();
    if let Some(path) = args.get(4) {
        let flat: Vec<f64> = outs.iter().flatten().flatten().copied().collect();
        if let Ok(bytes) = std::fs::read(path) {
            let old: Vec<f64> = bytes.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
            let (mut lo, mut hi) = ([f64::MAX; 3], [f64::MIN; 3]);
            for p in outs[0].iter() {
                for k in 0..3 {
                    lo[k] = lo[k].min(p[k]);
                    hi[k] = hi[k].max(p[k]);
                }
            }
            let side = (0..3).map(|k| hi[k] - lo[k]).fold(0.0, f64::max);
            let worst = old.iter().zip(&flat).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            println!("largest difference over the bbox: {:.3e}", worst / side);
        } else {
            std::fs::write(path, flat.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
            println!("reference written");
        }
    }
}
