//! Per-triangle deformation gradients and their rotations (Sumner & Popović 2004).
//!
//! The paper (§6.1) "obtain[s] transformations of all the individual triangles" of each
//! registered example before clustering them into abstract bones. A triangle's frame is its
//! two edges plus the normal scaled by `1/√|e1 × e2|` (so the third column scales like the
//! edges); the gradient maps the reference frame onto the example frame:
//! `F = [e1 e2 n'] · [e1ʳ e2ʳ n'ʳ]⁻¹`.

use crate::mesh::{p, validate_points};
use crate::{Error, Result, TriMesh, Vec3};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

/// The frame `[e1 e2 n']` of triangle `t` of `v`, with `n' = (e1 × e2)/√|e1 × e2|`
/// (zero third column for a degenerate triangle).
fn frame(v: &[Vec3], t: [usize; 3]) -> Matrix3<f64> {
    let e1 = p(v, t[1]) - p(v, t[0]);
    let e2 = p(v, t[2]) - p(v, t[0]);
    let c = e1.cross(&e2);
    let len = c.norm();
    let n = if len > 0.0 { c / len.sqrt() } else { Vector3::zeros() };
    Matrix3::from_columns(&[e1, e2, n])
}

/// Errors unless `example` has `reference`'s #V finite positions.
pub(crate) fn validate_example(reference: &TriMesh, example: &[Vec3]) -> Result<()> {
    if example.len() != reference.n_vertices() {
        return Err(Error::ShapeMismatch { what: "example vertex count", expected: reference.n_vertices(), got: example.len() });
    }
    validate_points("example vertex", example)
}

/// The inverse reference frames, #T; errors on a degenerate reference triangle.
fn inverse_reference_frames(reference: &TriMesh) -> Result<Vec<Matrix3<f64>>> {
    let v = reference.vertices();
    reference
        .faces()
        .par_iter()
        .enumerate()
        .map(|(f, &t)| {
            frame(v, t).try_inverse().ok_or_else(|| {
                Error::InvalidInput(format!("reference triangle {f} is degenerate: its deformation gradient is undefined"))
            })
        })
        .collect()
}

/// The deformation gradients `example_from_reference` of every triangle, #T 3×3 matrices.
///
/// `example`: #V positions of the same topology as `reference`. A rigid motion of the
/// whole mesh gives its rotation for every triangle (translations cancel).
pub fn deformation_gradients(reference: &TriMesh, example: &[Vec3]) -> Result<Vec<Matrix3<f64>>> {
    validate_example(reference, example)?;
    let inv = inverse_reference_frames(reference)?;
    Ok(gradients_with(&inv, reference.faces(), example))
}

fn gradients_with(inv: &[Matrix3<f64>], faces: &[[usize; 3]], example: &[Vec3]) -> Vec<Matrix3<f64>> {
    faces.par_iter().zip(inv).map(|(&t, r)| frame(example, t) * r).collect()
}

/// The rotation factor `R` of the polar decomposition `F = R·S` (S symmetric), forced proper
/// (det +1) by flipping the least singular direction when `F` reflects (via SVD: `R = U·D·Vᵀ`).
pub fn polar_rotation(f: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = f.svd(true, true);
    let (u, v_t) = (svd.u.expect("requested U"), svd.v_t.expect("requested Vᵀ"));
    let d = (u * v_t).determinant().signum();
    u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * v_t
}

/// Per-triangle rotations of every example: #F × #T unit quaternions `example_from_reference`.
///
/// `examples`: #F lists of #V positions, each of `reference`'s topology. The rotation is the
/// proper polar factor of the deformation gradient. Signs are consistent per triangle: the
/// first example's quaternion has `w ≥ 0` (the hemisphere of the rest pose, the identity),
/// and every later example's lies in the hemisphere of the first (`q_f · q_0 ≥ 0`), so
/// sequences can be blended and compared entry by entry.
pub fn triangle_rotations(reference: &TriMesh, examples: &[Vec<Vec3>]) -> Result<Vec<Vec<UnitQuaternion<f64>>>> {
    let q = triangle_rotation_matrices(reference, examples)?
        .iter()
        .map(|ex| ex.iter().map(|r| UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r))).collect())
        .collect();
    Ok(make_sign_consistent(q))
}

/// Per-triangle rotation matrices of every example, #F × #T (the matrices of
/// [`triangle_rotations`], which have no sign ambiguity).
pub fn triangle_rotation_matrices(reference: &TriMesh, examples: &[Vec<Vec3>]) -> Result<Vec<Vec<Matrix3<f64>>>> {
    for ex in examples {
        validate_example(reference, ex)?;
    }
    let inv = inverse_reference_frames(reference)?;
    Ok(examples
        .iter()
        .map(|ex| gradients_with(&inv, reference.faces(), ex).par_iter().map(polar_rotation).collect())
        .collect())
}

/// Flips quaternions in place so that, per triangle, example 0 has `w ≥ 0` and the others
/// agree with example 0 (`q_f · q_0 ≥ 0`).
fn make_sign_consistent(mut q: Vec<Vec<UnitQuaternion<f64>>>) -> Vec<Vec<UnitQuaternion<f64>>> {
    let Some((first, rest)) = q.split_first_mut() else { return q };
    for (t, q0) in first.iter_mut().enumerate() {
        if q0.w < 0.0 {
            *q0 = UnitQuaternion::new_unchecked(-q0.into_inner());
        }
        for ex in rest.iter_mut() {
            if ex[t].coords.dot(&q0.coords) < 0.0 {
                ex[t] = UnitQuaternion::new_unchecked(-ex[t].into_inner());
            }
        }
    }
    q
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::tests::octahedron;
    use nalgebra::Unit;

    fn rotate(v: &[Vec3], r: &Matrix3<f64>, t: Vector3<f64>) -> Vec<Vec3> {
        v.iter().map(|&q| (r * Vector3::from(q) + t).into()).collect()
    }

    #[test]
    fn identity_and_rigid_motions() {
        let m = octahedron();
        for g in deformation_gradients(&m, m.vertices()).unwrap() {
            assert!((g - Matrix3::identity()).abs().max() < 1e-12);
        }
        // Angles up to nearly π: the polar factor must still be that rotation.
        for (k, angle) in [0.3, 1.7, 3.1].into_iter().enumerate() {
            let axis = Unit::new_normalize(Vector3::new(0.2 + k as f64, -0.7, 0.4));
            let r = *Rotation3::from_axis_angle(&axis, angle).matrix();
            let moved = rotate(m.vertices(), &r, Vector3::new(3.0, -1.0, 0.5));
            for g in deformation_gradients(&m, &moved).unwrap() {
                assert!((g - r).abs().max() < 1e-12);
                assert!((polar_rotation(&g) - r).abs().max() < 1e-12);
            }
        }
    }

    #[test]
    fn polar_rotation_is_proper_and_strips_stretch() {
        let axis = Unit::new_normalize(Vector3::new(1.0, 2.0, 3.0));
        let r = *Rotation3::from_axis_angle(&axis, 0.9).matrix();
        let s = Matrix3::new(2.0, 0.3, 0.0, 0.3, 1.0, 0.1, 0.0, 0.1, 0.5);
        assert!((polar_rotation(&(r * s)) - r).abs().max() < 1e-12);
        let reflect = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let q = polar_rotation(&(r * reflect));
        assert!((q.determinant() - 1.0).abs() < 1e-12);
        assert!((q.transpose() * q - Matrix3::identity()).abs().max() < 1e-12);
    }

    #[test]
    fn quaternions_are_sign_consistent() {
        let m = octahedron();
        let axis = Unit::new_normalize(Vector3::new(0.0, 0.0, 1.0));
        // Angles past π: the raw quaternion of 3.5 rad sits in the other hemisphere of 2.9 rad.
        let angles = [2.9, 3.5, 0.0, -3.0];
        let examples: Vec<Vec<Vec3>> = angles
            .iter()
            .map(|&a| rotate(m.vertices(), Rotation3::from_axis_angle(&axis, a).matrix(), Vector3::zeros()))
            .collect();
        let q = triangle_rotations(&m, &examples).unwrap();
        assert_eq!((q.len(), q[0].len()), (4, m.n_faces()));
        for t in 0..m.n_faces() {
            assert!(q[0][t].w >= 0.0);
            for (f, &a) in angles.iter().enumerate() {
                assert!(q[f][t].coords.dot(&q[0][t].coords) >= 0.0);
                let want = UnitQuaternion::from_axis_angle(&axis, a);
                assert!(q[f][t].angle_to(&want) < 1e-9, "example {f}");
            }
        }
    }

    #[test]
    fn rejects_bad_input() {
        let m = octahedron();
        assert!(matches!(deformation_gradients(&m, &m.vertices()[..5]), Err(Error::ShapeMismatch { .. })));
        let mut nan = m.vertices().to_vec();
        nan[2][0] = f64::NAN;
        assert!(matches!(triangle_rotations(&m, &[nan]), Err(Error::NonFinite { index: 2, .. })));
        let flat = TriMesh::new(vec![[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], vec![[0, 1, 2]]).unwrap();
        let e = deformation_gradients(&flat, flat.vertices()).unwrap_err();
        assert!(e.to_string().contains("degenerate"), "{e}");
    }
}
