//! The orbit camera: a target point, yaw and pitch about it (+y up) and a distance, with the
//! orbit/pan/dolly gestures of DCC tools and the pixel ↔ world mappings used for picking and
//! for dragging points in the camera-parallel plane.

use nalgebra::{Matrix4, Point3, Vector3, Vector4};

/// An orbit camera looking at `target` from `distance` away.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub target: Vector3<f32>,
    /// Rotation about +y, radians (0: looking down −z).
    pub yaw: f32,
    /// Elevation, radians, clamped to ±89°.
    pub pitch: f32,
    pub distance: f32,
    /// Vertical field of view, radians.
    pub fovy: f32,
}

impl Default for Camera {
    fn default() -> Self {
        Camera { target: Vector3::zeros(), yaw: 0.5, pitch: 0.35, distance: 3.0, fovy: 40f32.to_radians() }
    }
}

impl Camera {
    /// A camera that frames the box `lo..hi` from the default direction.
    pub fn framing(lo: [f64; 3], hi: [f64; 3]) -> Camera {
        let c = Vector3::new((lo[0] + hi[0]) as f32, (lo[1] + hi[1]) as f32, (lo[2] + hi[2]) as f32) * 0.5;
        let r = 0.5 * ((0..3).map(|d| (hi[d] - lo[d]).powi(2)).sum::<f64>().sqrt() as f32).max(1e-6);
        let mut cam = Camera { target: c, ..Camera::default() };
        cam.distance = r / (0.5 * cam.fovy).sin() * 1.05;
        cam
    }

    /// Unit vector from the target towards the eye.
    fn back(&self) -> Vector3<f32> {
        Vector3::new(self.pitch.cos() * self.yaw.sin(), self.pitch.sin(), self.pitch.cos() * self.yaw.cos())
    }

    /// The eye position.
    pub fn eye(&self) -> Vector3<f32> {
        self.target + self.back() * self.distance
    }

    /// The viewing direction (unit, eye → target).
    pub fn forward(&self) -> Vector3<f32> {
        -self.back()
    }

    /// `camera_from_world`.
    pub fn view(&self) -> Matrix4<f32> {
        Matrix4::look_at_rh(&Point3::from(self.eye()), &Point3::from(self.target), &Vector3::y())
    }

    /// `clip_from_camera`, right-handed with depth in 0..1 (wgpu), near and far scaled to the distance.
    pub fn projection(&self, aspect: f32) -> Matrix4<f32> {
        let (near, far) = (self.distance * 0.01, self.distance * 100.0);
        let f = 1.0 / (0.5 * self.fovy).tan();
        #[rustfmt::skip]
        let m = Matrix4::new(
            f / aspect, 0.0, 0.0, 0.0,
            0.0, f, 0.0, 0.0,
            0.0, 0.0, far / (near - far), near * far / (near - far),
            0.0, 0.0, -1.0, 0.0,
        );
        m
    }

    /// `clip_from_world` for a viewport of `size` pixels.
    pub fn clip_from_world(&self, size: [f32; 2]) -> Matrix4<f32> {
        self.projection(size[0] / size[1].max(1.0)) * self.view()
    }

    /// Pixel position (origin top left) and clip depth of a world point; `None` behind the eye.
    pub fn project(&self, p: [f64; 3], size: [f32; 2]) -> Option<([f32; 2], f32)> {
        let c = self.clip_from_world(size) * Vector4::new(p[0] as f32, p[1] as f32, p[2] as f32, 1.0);
        if c.w <= 1e-9 {
            return None;
        }
        let n = c.xyz() / c.w;
        Some(([(n.x + 1.0) * 0.5 * size[0], (1.0 - n.y) * 0.5 * size[1]], n.z))
    }

    /// The world ray (origin, unit direction) through a pixel.
    pub fn ray(&self, pixel: [f32; 2], size: [f32; 2]) -> (Vector3<f32>, Vector3<f32>) {
        let inv = self.clip_from_world(size).try_inverse().expect("a perspective view is invertible");
        let ndc = [pixel[0] / size[0] * 2.0 - 1.0, 1.0 - pixel[1] / size[1] * 2.0];
        let unproject = |z: f32| {
            let w = inv * Vector4::new(ndc[0], ndc[1], z, 1.0);
            w.xyz() / w.w
        };
        let (a, b) = (unproject(0.0), unproject(1.0));
        (a, (b - a).normalize())
    }

    /// Where the ray through `pixel` meets the camera-parallel plane through `anchor`: the
    /// drag target of a picked point.
    pub fn on_parallel_plane(&self, anchor: [f64; 3], pixel: [f32; 2], size: [f32; 2]) -> [f64; 3] {
        let (o, d) = self.ray(pixel, size);
        let n = self.forward();
        let a = Vector3::new(anchor[0] as f32, anchor[1] as f32, anchor[2] as f32);
        let t = (a - o).dot(&n) / d.dot(&n);
        let p = o + d * t;
        [p.x as f64, p.y as f64, p.z as f64]
    }

    /// Turntable orbit by a pixel drag.
    pub fn orbit(&mut self, dx: f32, dy: f32) {
        self.yaw -= dx * 0.008;
        self.pitch = (self.pitch + dy * 0.008).clamp(-89f32.to_radians(), 89f32.to_radians());
    }

    /// Pan so the point under the cursor follows it (pixel drag in a viewport `height` tall).
    pub fn pan(&mut self, dx: f32, dy: f32, height: f32) {
        let per_pixel = 2.0 * self.distance * (0.5 * self.fovy).tan() / height.max(1.0);
        let right = self.forward().cross(&Vector3::y()).normalize();
        let up = right.cross(&self.forward());
        self.target += (-right * dx + up * dy) * per_pixel;
    }

    /// Dolly towards the target by `factor` (> 1 moves closer).
    pub fn zoom(&mut self, factor: f32) {
        self.distance = (self.distance / factor.max(1e-3)).max(1e-4);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_and_ray_agree() {
        let cam = Camera::framing([-1.0, -0.5, -0.2], [1.0, 0.5, 0.2]);
        let size = [640.0, 480.0];
        let p = [0.3, -0.2, 0.1];
        let (px, _) = cam.project(p, size).unwrap();
        let q = cam.on_parallel_plane(p, px, size);
        for d in 0..3 {
            assert!((p[d] - q[d]).abs() < 1e-4, "{p:?} vs {q:?}");
        }
        let (centre, _) = cam.project([0.0, 0.0, 0.0], size).unwrap();
        assert!((centre[0] - 320.0).abs() < 1e-3 && (centre[1] - 240.0).abs() < 1e-3);
    }

    #[test]
    fn pan_moves_the_target_with_the_cursor() {
        let mut cam = Camera::default();
        let size = [400.0, 400.0];
        let before = cam.project([0.0; 3], size).unwrap().0;
        cam.pan(10.0, 0.0, 400.0);
        let after = cam.project([0.0; 3], size).unwrap().0;
        assert!((after[0] - before[0] - 10.0).abs() < 0.1, "{before:?} → {after:?}");
    }
}
