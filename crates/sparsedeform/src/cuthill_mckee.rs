//! Cuthill–McKee vertex order (Cuthill & McKee 1969, with the pseudo-peripheral start of
//! George & Liu 1979): breadth-first levels from a vertex at the end of a long path, each
//! level's vertices in the order they were reached, neighbours by increasing degree. An
//! edge joins vertices of the same or adjacent levels, so in this order its two ends are at
//! most about two level widths apart (the mesh's *bandwidth*: 730 for the demo hand's 50,434
//! vertices, where the Loop-subdivided input order puts half the edges' ends more than
//! 4,096 apart). The per-frame passes of [`crate::poisson_translation`] walk vertices and
//! edges in this order, so the vertices a run of edges touches stay in cache.

/// The order of `n_vertices` vertices under `edges` (`#E` pairs, each index below
/// `n_vertices`; repeats and self-loops allowed): position `p` holds vertex `order[p]`, a
/// permutation of `0..n_vertices`. Deterministic: connected pieces in the order of their
/// lowest vertex, ties in degree broken by vertex index. Not reversed (the reverse order,
/// RCM, reduces Cholesky fill; the bandwidth is the same).
#[track_caller]
pub fn cuthill_mckee(n_vertices: usize, edges: &[[usize; 2]]) -> Vec<u32> {
    assert!(n_vertices < u32::MAX as usize, "cuthill_mckee: vertex count {n_vertices} does not fit 32 bits");
    let mut offsets = vec![0usize; n_vertices + 1];
    for &[a, b] in edges {
        assert!(a < n_vertices && b < n_vertices, "cuthill_mckee: edge ({a}, {b}) of {n_vertices} vertices");
        if a != b {
            offsets[a + 1] += 1;
            offsets[b + 1] += 1;
        }
    }
    for v in 0..n_vertices {
        offsets[v + 1] += offsets[v];
    }
    let mut next = offsets.clone();
    let mut adjacent = vec![0u32; offsets[n_vertices]];
    for &[a, b] in edges {
        if a != b {
            adjacent[next[a]] = b as u32;
            next[a] += 1;
            adjacent[next[b]] = a as u32;
            next[b] += 1;
        }
    }
    let degree = |v: u32| offsets[v as usize + 1] - offsets[v as usize];
    // Each vertex's neighbours once, by (degree, index): the visiting order of a level.
    for v in 0..n_vertices {
        let row = &mut adjacent[offsets[v]..offsets[v + 1]];
        row.sort_unstable_by_key(|&u| (offsets[u as usize + 1] - offsets[u as usize], u));
    }
    let mut level = vec![u32::MAX; n_vertices];
    let mut order: Vec<u32> = Vec::with_capacity(n_vertices);
    // Breadth-first from `start` over unvisited vertices (`mark` the visit's number), the
    // reached vertices appended to `out`; returns the number of levels.
    let bfs = |start: u32, mark: u32, level: &mut [u32], out: &mut Vec<u32>, depth: &mut Vec<u32>| -> usize {
        let first = out.len();
        level[start as usize] = mark;
        out.push(start);
        depth.clear();
        depth.push(0);
        let mut head = first;
        while head < out.len() {
            let v = out[head];
            let d = depth[head - first];
            head += 1;
            for &u in &adjacent[offsets[v as usize]..offsets[v as usize + 1]] {
                if level[u as usize] != mark {
                    level[u as usize] = mark;
                    out.push(u);
                    depth.push(d + 1);
                }
            }
        }
        *depth.last().unwrap_or(&0) as usize + 1
    };
    let (mut scratch, mut depth) = (Vec::new(), Vec::new());
    let mut visits = 0u32;
    for seed in 0..n_vertices as u32 {
        if level[seed as usize] != u32::MAX {
            continue;
        }
        // Pseudo-peripheral start: from the piece's lowest vertex, move to the lowest-degree
        // vertex of the last level while that lengthens the eccentricity (a few rounds).
        let mut start = seed;
        let mut levels = 0;
        for _ in 0..8 {
            scratch.clear();
            let n = bfs(start, visits, &mut level, &mut scratch, &mut depth);
            visits += 1;
            if n <= levels {
                break;
            }
            levels = n;
            let last = *depth.last().expect("the start itself");
            let candidate = scratch.iter().zip(&depth).filter(|&(_, &d)| d == last).map(|(&v, _)| v).min_by_key(|&v| (degree(v), v));
            match candidate {
                Some(c) if c != start => start = c,
                _ => break,
            }
        }
        // The visits above marked the piece with numbers below `visits`; the final one
        // marks it with `u32::MAX - 1` (visited for good) and appends it to the order.
        bfs(start, u32::MAX - 1, &mut level, &mut order, &mut depth);
        assert!(visits < u32::MAX - 2, "cuthill_mckee: visit counter");
    }
    debug_assert_eq!(order.len(), n_vertices);
    order
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid_edges(m: usize, n: usize) -> Vec<[usize; 2]> {
        let mut faces = Vec::new();
        for i in 0..m - 1 {
            for j in 0..n - 1 {
                let v = i * n + j;
                faces.push([v, v + n, v + 1]);
                faces.push([v + 1, v + n, v + n + 1]);
            }
        }
        crate::mesh::edges(&faces)
    }

    fn bandwidth(order: &[u32], edges: &[[usize; 2]]) -> usize {
        let mut position = vec![0usize; order.len()];
        for (p, &v) in order.iter().enumerate() {
            position[v as usize] = p;
        }
        edges.iter().map(|&[a, b]| position[a].abs_diff(position[b])).max().unwrap_or(0)
    }

    fn is_permutation(order: &[u32], n: usize) -> bool {
        let mut seen = vec![false; n];
        order.len() == n && order.iter().all(|&v| !std::mem::replace(&mut seen[v as usize], true))
    }

    #[test]
    fn a_shuffled_strip_gets_the_bandwidth_of_its_short_side() {
        // A 6 × 200 triangulated strip, its vertices shuffled: the order walks along the long
        // side, so an edge's ends are at most about two rows of 6 apart.
        let (m, n) = (200, 6);
        let edges = grid_edges(m, n);
        let nv = m * n;
        let shuffle: Vec<usize> = (0..nv).map(|v| (v * 7919) % nv).collect();
        let shuffled: Vec<[usize; 2]> = edges.iter().map(|&[a, b]| [shuffle[a], shuffle[b]]).collect();
        assert!(bandwidth(&(0..nv as u32).collect::<Vec<_>>(), &shuffled) > 500);
        let order = cuthill_mckee(nv, &shuffled);
        assert!(is_permutation(&order, nv));
        assert!(bandwidth(&order, &shuffled) <= 2 * n + 2, "bandwidth {}", bandwidth(&order, &shuffled));
        assert_eq!(order, cuthill_mckee(nv, &shuffled), "deterministic");
    }

    #[test]
    fn pieces_isolated_vertices_repeats_and_no_edges() {
        // Two strips, an isolated vertex between them, a repeated edge and a self-loop.
        let mut edges = grid_edges(10, 3);
        edges.extend(grid_edges(8, 4).iter().map(|&[a, b]| [a + 31, b + 31]));
        edges.push(edges[0]);
        edges.push([5, 5]);
        let nv = 31 + 32;
        let order = cuthill_mckee(nv, &edges);
        assert!(is_permutation(&order, nv));
        // The first piece first (its lowest vertex is 0), then the isolated 30, then the second.
        assert!(order[..30].iter().all(|&v| v < 30) && order[30] == 30);
        assert!(bandwidth(&order, &edges) <= 2 * 4 + 2);
        assert!(cuthill_mckee(0, &[]).is_empty());
        assert_eq!(cuthill_mckee(3, &[]), vec![0, 1, 2]);
    }
}
