//! Geometry-local control sets (§6.1.1): each bone listens only to its `kc` geodesically
//! nearest control points (by shortest paths along the edges), so distant parts (thumb
//! and pinky) are not falsely coupled.

use crate::mesh::p;
use crate::{Error, Result, TriMesh};
use rayon::prelude::*;
use nalgebra::Vector3;

/// For each bone, the mesh vertex nearest to the centre of the vertices it controls, #B.
///
/// `face_bone`: #T bone index per triangle; a bone's vertices are those of its triangles.
/// A bone with no triangle is an error (bones are renumbered densely after clustering).
pub fn bone_centre_vertices(mesh: &TriMesh, face_bone: &[usize], n_bones: usize) -> Result<Vec<usize>> {
    if face_bone.len() != mesh.n_faces() {
        return Err(Error::ShapeMismatch { what: "bone per triangle", expected: mesh.n_faces(), got: face_bone.len() });
    }
    let v = mesh.vertices();
    // Each vertex counted once per bone: mark with the last bone that counted it.
    let mut seen = vec![usize::MAX; v.len()];
    let mut members: Vec<Vec<usize>> = vec![Vec::new(); n_bones];
    let mut order: Vec<usize> = (0..face_bone.len()).collect();
    order.sort_by_key(|&f| face_bone[f]);
    for f in order {
        let b = face_bone[f];
        if b >= n_bones {
            return Err(Error::IndexOutOfRange { what: "bone", index: b, len: n_bones });
        }
        for &i in &mesh.faces()[f] {
            if seen[i] != b {
                seen[i] = b;
                members[b].push(i);
            }
        }
    }
    members
        .iter()
        .enumerate()
        .map(|(b, m)| {
            if m.is_empty() {
                return Err(Error::InvalidInput(format!("bone {b} has no triangles")));
            }
            let c = m.iter().fold(Vector3::zeros(), |acc, &i| acc + p(v, i)) / m.len() as f64;
            // The nearest of the bone's own vertices keeps the centre on the bone even when
            // the mean falls off the surface (a curved bone); ties to the lowest index.
            Ok(*m.iter().min_by(|&&a, &&b| (p(v, a) - c).norm_squared().total_cmp(&(p(v, b) - c).norm_squared()).then(a.cmp(&b))).expect("non-empty"))
        })
        .collect()
}

/// Per-control shortest-path distances along the mesh edges (Dijkstra), `K × #V`: an upper
/// bound of the geodesic distance that never breaks down. The heat method does on meshes
/// with very uneven triangles (the face's 1.4-long triangles beside 0.017 mean edges, where
/// heat at `t = h²` cannot cross them): far vertices come out nearer than their Euclidean
/// distance, which scrambles the nearest-control sets. Unreachable vertices get `+∞`.
pub fn edge_path_distances(mesh: &TriMesh, controls: &[usize]) -> Result<Vec<Vec<f64>>> {
    let adj = edge_graph(mesh, controls, "control vertex")?;
    Ok(controls.par_iter().map(|&s| dijkstra(&adj, &[s])).collect())
}

/// The shortest-path distance along the mesh edges from the nearest of `sources` to every
/// vertex, #V (one multi-source Dijkstra; `+∞` where unreachable). See [`edge_path_distances`].
pub fn nearest_edge_path_distance(mesh: &TriMesh, sources: &[usize]) -> Result<Vec<f64>> {
    if sources.is_empty() {
        return Err(Error::InvalidInput("edge-path distances need at least one source vertex".into()));
    }
    Ok(dijkstra(&edge_graph(mesh, sources, "source vertex")?, sources))
}

/// The mesh's edges as weighted adjacency lists, after checking `sources` index vertices.
pub(crate) fn edge_graph(mesh: &TriMesh, sources: &[usize], what: &'static str) -> Result<Vec<Vec<(usize, f64)>>> {
    let n = mesh.n_vertices();
    if let Some(&index) = sources.iter().find(|&&c| c >= n) {
        return Err(Error::IndexOutOfRange { what, index, len: n });
    }
    let v = mesh.vertices();
    let mut adj: Vec<Vec<(usize, f64)>> = vec![Vec::new(); n];
    for [a, b] in mesh.edges() {
        let l = (0..3).map(|k| (v[a][k] - v[b][k]).powi(2)).sum::<f64>().sqrt();
        adj[a].push((b, l));
        adj[b].push((a, l));
    }
    Ok(adj)
}

/// Dijkstra over `adj` from every vertex of `sources` at distance 0.
fn dijkstra(adj: &[Vec<(usize, f64)>], sources: &[usize]) -> Vec<f64> {
    let mut d = vec![f64::INFINITY; adj.len()];
    for &s in sources {
        d[s] = 0.0;
    }
    dijkstra_from(adj, &mut d, &vec![false; adj.len()]);
    d
}

/// Dijkstra over `adj` continuing the finite entries of `d` (non-negative start distances):
/// every other vertex gets the least start distance plus edge path; vertices marked `fixed`
/// keep their value (a path through one goes on from that value).
pub(crate) fn dijkstra_from(adj: &[Vec<(usize, f64)>], d: &mut [f64], fixed: &[bool]) {
    use std::cmp::Reverse;
    use std::collections::BinaryHeap;
    // f64 distances are non-negative, so their bit patterns order like the values.
    let mut heap: BinaryHeap<_> = d.iter().enumerate().filter(|(_, x)| x.is_finite()).map(|(i, x)| Reverse((x.to_bits(), i))).collect();
    while let Some(Reverse((bits, u))) = heap.pop() {
        let du = f64::from_bits(bits);
        if du > d[u] {
            continue;
        }
        for &(w, l) in &adj[u] {
            let nd = du + l;
            if !fixed[w] && nd < d[w] {
                d[w] = nd;
                heap.push(Reverse((nd.to_bits(), w)));
            }
        }
    }
}

/// The `kc` control points nearest to each bone centre (indices into `controls`, nearest
/// first, ties by index), #B × min(kc, K). `distances` is [`edge_path_distances`]' output.
pub fn geometry_local_controls(distances: &[Vec<f64>], centres: &[usize], kc: usize) -> Result<Vec<Vec<usize>>> {
    if kc == 0 {
        return Err(Error::InvalidInput("kc (local control points per bone) must be at least 1".into()));
    }
    if distances.is_empty() {
        return Err(Error::InvalidInput("there are no control points".into()));
    }
    let nv = distances[0].len();
    centres
        .iter()
        .map(|&v| {
            if v >= nv {
                return Err(Error::IndexOutOfRange { what: "bone centre vertex", index: v, len: nv });
            }
            let mut k: Vec<usize> = (0..distances.len()).collect();
            k.sort_by(|&a, &b| distances[a][v].total_cmp(&distances[b][v]).then(a.cmp(&b)));
            k.truncate(kc);
            Ok(k)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geodesic::tests::grid;

    #[test]
    fn edge_path_distances_bound_the_geodesic_and_reach_everything() {
        let n = 21;
        let m = grid(n);
        let v = m.vertices();
        let d = edge_path_distances(&m, &[0, n * n - 1]).unwrap();
        for (s, field) in [0, n * n - 1].into_iter().zip(&d) {
            assert_eq!(field[s], 0.0);
            for (i, &x) in field.iter().enumerate() {
                let euclid = (0..3).map(|k| (v[i][k] - v[s][k]).powi(2)).sum::<f64>().sqrt();
                // Never below the straight line, at most √2 over it on a triangulated grid.
                assert!(x >= euclid - 1e-12 && x <= std::f64::consts::SQRT_2 * euclid + 1e-12, "{i}: {x} vs {euclid}");
            }
        }
        // Symmetric: the distance between the two sources either way.
        assert!((d[0][n * n - 1] - d[1][0]).abs() < 1e-12);
        // Another component is unreachable: +∞, not a wrong finite distance.
        let mut verts = v.to_vec();
        let mut faces = m.faces().to_vec();
        let o = verts.len();
        verts.extend([[5.0, 5.0, 0.0], [6.0, 5.0, 0.0], [5.0, 6.0, 0.0]]);
        faces.push([o, o + 1, o + 2]);
        let two = TriMesh::new(verts, faces).unwrap();
        let d = edge_path_distances(&two, &[0]).unwrap();
        assert!(d[0][o].is_infinite() && d[0][n * n - 1].is_finite());
        assert!(matches!(edge_path_distances(&two, &[o + 3]), Err(Error::IndexOutOfRange { .. })));
    }

    #[test]
    fn nearest_controls_on_a_plane() {
        let n = 21;
        let m = grid(n);
        // Bones: left and right halves of the grid (by triangle centroid).
        let face_bone: Vec<usize> = m.faces().iter().map(|t| {
            let x: f64 = t.iter().map(|&i| m.vertices()[i][0]).sum::<f64>() / 3.0;
            usize::from(x > 0.5)
        }).collect();
        let centres = bone_centre_vertices(&m, &face_bone, 2).unwrap();
        let cx: Vec<f64> = centres.iter().map(|&c| m.vertices()[c][0]).collect();
        assert!((cx[0] - 0.25).abs() < 0.06 && (cx[1] - 0.75).abs() < 0.06, "{cx:?}");
        // Controls: left corners first, then right corners, then the centre.
        let controls = [0, n * (n - 1), n - 1, n * n - 1, (n / 2) * n + n / 2];
        let d = edge_path_distances(&m, &controls).unwrap();
        let local = geometry_local_controls(&d, &centres, 3).unwrap();
        let mut left = local[0].clone();
        left.sort();
        let mut right = local[1].clone();
        right.sort();
        assert_eq!(left, vec![0, 1, 4]);
        assert_eq!(right, vec![2, 3, 4]);
        // kc larger than K: every control, nearest first.
        assert_eq!(geometry_local_controls(&d, &centres, 99).unwrap()[0].len(), 5);
        assert!(geometry_local_controls(&d, &centres, 0).is_err());
        assert!(bone_centre_vertices(&m, &face_bone, 3).unwrap_err().to_string().contains("bone 2"));
    }
}
