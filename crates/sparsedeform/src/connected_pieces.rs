//! Connected pieces of a triangle mesh and the check that every piece carries a control point.
//!
//! A piece with no control point has nothing that says where it goes: the Poisson solve
//! (§6.1.3) leaves its bones' translations free up to the weak translation prior, so it
//! drifts (measured: 15 units on a mesh of bounding box 3.4), and the vertex baselines only
//! blend it with the examples. Training refuses such a mesh with the piece named, instead
//! of returning silently wrong poses.

use crate::{Error, Result};

/// The piece of each vertex: `#V` labels in `0..n_pieces`, numbered in order of their
/// lowest vertex; vertices of no triangle are pieces of their own.
///
/// Two vertices are in one piece when a chain of triangles sharing vertices joins them.
pub fn connected_pieces(faces: &[[usize; 3]], n_vertices: usize) -> (Vec<usize>, usize) {
    let mut parent: Vec<usize> = (0..n_vertices).collect();
    fn root(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }
    for t in faces {
        for k in 1..3 {
            let (a, b) = (root(&mut parent, t[0]), root(&mut parent, t[k]));
            if a != b {
                parent[a.max(b)] = a.min(b);
            }
        }
    }
    let mut label = vec![usize::MAX; n_vertices];
    let mut n = 0;
    for v in 0..n_vertices {
        let r = root(&mut parent, v);
        if label[r] == usize::MAX {
            label[r] = n;
            n += 1;
        }
        label[v] = label[r];
    }
    (label, n)
}

/// Errors unless every piece with a triangle holds at least one of `controls` (#K vertex
/// indices, in range); the message gives the piece's size and one of its vertices.
///
/// Vertices of no triangle are not checked: they belong to no surface (stray OBJ vertices).
pub fn require_controlled_pieces(faces: &[[usize; 3]], n_vertices: usize, controls: &[usize]) -> Result<()> {
    let (label, n) = connected_pieces(faces, n_vertices);
    if n <= 1 {
        return Ok(());
    }
    let mut controlled = vec![false; n];
    for &c in controls {
        controlled[label[c]] = true;
    }
    let mut size = vec![0usize; n];
    let mut first = vec![usize::MAX; n];
    let mut surface = vec![false; n];
    for (v, &p) in label.iter().enumerate() {
        size[p] += 1;
        first[p] = first[p].min(v);
    }
    for t in faces {
        surface[label[t[0]]] = true;
    }
    match (0..n).find(|&p| surface[p] && !controlled[p]) {
        None => Ok(()),
        Some(p) => Err(Error::InvalidInput(format!(
            "the mesh has {n} connected pieces and piece {p} ({} vertices, e.g. vertex {}) has no control point: \
             nothing would place it; add a control point on it or remove it from the mesh",
            size[p], first[p]
        ))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two separate triangles and a stray vertex.
    const FACES: [[usize; 3]; 2] = [[0, 1, 2], [3, 5, 4]];

    #[test]
    fn labels_pieces_in_vertex_order() {
        let (label, n) = connected_pieces(&FACES, 7);
        assert_eq!((label, n), (vec![0, 0, 0, 1, 1, 1, 2], 3));
        // A shared vertex joins two triangles.
        let (label, n) = connected_pieces(&[[0, 1, 2], [2, 3, 4], [5, 6, 7]], 8);
        assert_eq!((label, n), (vec![0, 0, 0, 0, 0, 1, 1, 1], 2));
    }

    #[test]
    fn a_piece_without_controls_is_named() {
        assert!(require_controlled_pieces(&FACES, 7, &[1, 4]).is_ok());
        let e = require_controlled_pieces(&FACES, 7, &[0, 2]).unwrap_err().to_string();
        assert!(e.contains("piece 1 (3 vertices, e.g. vertex 3) has no control point"), "{e}");
        // A stray vertex (no triangle) needs no control; one piece needs no check.
        assert!(require_controlled_pieces(&FACES[..1], 4, &[0]).is_ok());
    }
}
