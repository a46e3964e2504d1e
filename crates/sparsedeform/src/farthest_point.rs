//! Farthest-point sampling by geodesic distance: a suggestion of control points.

use crate::local_controls::edge_path_distances;
use crate::{Error, Result, TriMesh};

/// `n` vertex indices spread over the surface, each the vertex geodesically farthest from
/// those before it (Eldar et al. 1997), by shortest paths along the mesh's edges
/// ([`edge_path_distances`]: the heat method's far field breaks down on meshes with very
/// uneven triangles, which clustered the samples on the horse). Deterministic: the first sample is the vertex
/// farthest from `start` (default: the vertex nearest the centroid), so extremities come
/// first; ties go to the lowest index.
pub fn farthest_points(mesh: &TriMesh, n: usize, start: Option<usize>) -> Result<Vec<usize>> {
    let nv = mesh.n_vertices();
    if n == 0 || n > nv {
        return Err(Error::InvalidInput(format!("cannot choose {n} control points on a mesh of {nv} vertices")));
    }
    let start = match start {
        Some(s) if s >= nv => return Err(Error::IndexOutOfRange { what: "start vertex", index: s, len: nv }),
        Some(s) => s,
        None => nearest_to_centroid(mesh.vertices()),
    };
    let distance = |s: usize| -> Result<Vec<f64>> { Ok(edge_path_distances(mesh, &[s])?.remove(0)) };
    let mut nearest = distance(start)?;
    let mut chosen: Vec<usize> = Vec::with_capacity(n);
    while chosen.len() < n {
        let next = argmax(&nearest, &chosen);
        chosen.push(next);
        let d = distance(next)?;
        if chosen.len() == 1 {
            nearest = d; // the start vertex only seeded the search
        } else {
            for (a, b) in nearest.iter_mut().zip(d) {
                *a = a.min(b);
            }
        }
    }
    Ok(chosen)
}

fn nearest_to_centroid(v: &[crate::Vec3]) -> usize {
    let mut c = [0.0; 3];
    for q in v {
        for k in 0..3 {
            c[k] += q[k] / v.len() as f64;
        }
    }
    let d2 = |q: &crate::Vec3| (0..3).map(|k| (q[k] - c[k]).powi(2)).sum::<f64>();
    (0..v.len()).min_by(|&a, &b| d2(&v[a]).total_cmp(&d2(&v[b]))).unwrap_or(0)
}

/// The index of the largest value not yet chosen (lowest index on ties).
fn argmax(values: &[f64], exclude: &[usize]) -> usize {
    let mut best = usize::MAX;
    for (i, &x) in values.iter().enumerate() {
        if exclude.contains(&i) {
            continue;
        }
        if best == usize::MAX || x > values[best] {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesic::tests::{grid, sphere};
    use crate::geodesic::{HeatGeodesic, HeatOptions};

    #[test]
    fn plane_corners_come_first() {
        let n = 21;
        let m = grid(n);
        let pts = farthest_points(&m, 4, None).unwrap();
        let mut got = pts.clone();
        got.sort();
        assert_eq!(got, vec![0, n - 1, n * (n - 1), n * n - 1]);
        // The fifth is the centre region, not another corner-ish point.
        let five = farthest_points(&m, 5, None).unwrap();
        assert_eq!(&five[..4], &pts[..]);
        let q = m.vertices()[five[4]];
        assert!((q[0] - 0.5).abs() < 0.2 && (q[1] - 0.5).abs() < 0.2, "{q:?}");
    }

    #[test]
    fn samples_are_distinct_and_spread() {
        let m = sphere(3);
        let g = HeatGeodesic::new(&m, HeatOptions::default()).unwrap();
        let pts = farthest_points(&m, 6, None).unwrap();
        let mut s = pts.clone();
        s.sort();
        s.dedup();
        assert_eq!(s.len(), 6);
        // On a sphere, 6 farthest points are roughly an octahedron: pairwise ≥ ~π/2 − slack.
        for (i, &a) in pts.iter().enumerate() {
            let d = g.distance(&[a]).unwrap();
            for &b in &pts[i + 1..] {
                assert!(d[b] > 1.3, "{a}-{b}: {}", d[b]);
            }
        }
        assert!(farthest_points(&m, 0, None).is_err());
        assert!(farthest_points(&m, 5, Some(1 << 20)).is_err());
    }
}
