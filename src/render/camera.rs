//! Cameras: an orbit camera for the viewport and the matrices every camera reduces to.

use glam::{Mat4, Vec3, Vec4};
use serde::{Deserialize, Serialize};

/// Right-handed look-at: the camera looks down its -Z axis, +Y up.
pub fn view_from_world(eye: Vec3, target: Vec3, up: Vec3) -> Mat4 {
    let forward = (target - eye).normalize_or(Vec3::NEG_Z);
    // When forward is parallel to up, any perpendicular up will do: pick a stable one.
    let mut right = forward.cross(up);
    if right.length_squared() < 1e-12 {
        right = forward.cross(if forward.x.abs() < 0.9 { Vec3::X } else { Vec3::Z });
    }
    let right = right.normalize();
    let cam_up = right.cross(forward);
    Mat4::from_cols(
        Vec4::new(right.x, cam_up.x, -forward.x, 0.0),
        Vec4::new(right.y, cam_up.y, -forward.y, 0.0),
        Vec4::new(right.z, cam_up.z, -forward.z, 0.0),
        Vec4::new(-right.dot(eye), -cam_up.dot(eye), forward.dot(eye), 1.0),
    )
}

/// Perspective projection to WebGPU clip space (depth 0 at `near`, 1 at `far`).
pub fn clip_from_view(fov_y_rad: f32, aspect: f32, near: f32, far: f32) -> Mat4 {
    let f = 1.0 / (0.5 * fov_y_rad).tan();
    let range = far / (near - far);
    Mat4::from_cols(
        Vec4::new(f / aspect, 0.0, 0.0, 0.0),
        Vec4::new(0.0, f, 0.0, 0.0),
        Vec4::new(0.0, 0.0, range, -1.0),
        Vec4::new(0.0, 0.0, range * near, 0.0),
    )
}

/// What the renderer needs of a camera.
#[derive(Clone, Copy, Debug)]
pub struct CameraMatrices {
    pub clip_from_world: Mat4,
    pub eye: Vec3,
}

/// A camera orbiting a target point; yaw about +Y, pitch towards +Y.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OrbitCamera {
    pub target: Vec3,
    pub yaw: f32,
    pub pitch: f32,
    pub distance: f32,
    pub fov_y_deg: f32,
}

impl Default for OrbitCamera {
    fn default() -> Self {
        let mut c = OrbitCamera { target: Vec3::ZERO, yaw: 0.6, pitch: 0.35, distance: 3.0, fov_y_deg: 30.0 };
        c.fit(Vec3::ZERO, 1.0);
        c
    }
}

impl OrbitCamera {
    pub fn eye(&self) -> Vec3 {
        let dir = Vec3::new(self.pitch.cos() * self.yaw.sin(), self.pitch.sin(), self.pitch.cos() * self.yaw.cos());
        self.target + self.distance * dir
    }
    pub fn view_from_world(&self) -> Mat4 {
        view_from_world(self.eye(), self.target, Vec3::Y)
    }
    pub fn matrices(&self, aspect: f32) -> CameraMatrices {
        let near = (self.distance * 0.01).max(1e-4);
        let far = self.distance * 10.0 + 10.0;
        let aspect = aspect.max(1e-3);
        // In a tall view keep the configured angle horizontally, so a fitted shape stays in frame.
        let half = 0.5 * self.fov_y_deg.to_radians();
        let fov_y = if aspect < 1.0 { 2.0 * (half.tan() / aspect).atan() } else { 2.0 * half };
        CameraMatrices {
            clip_from_world: clip_from_view(fov_y, aspect, near, far) * self.view_from_world(),
            eye: self.eye(),
        }
    }
    /// Rotate by a drag of (dx, dy) pixels.
    pub fn orbit(&mut self, dx: f32, dy: f32) {
        self.yaw -= dx * 0.008;
        self.pitch = (self.pitch + dy * 0.008).clamp(-1.55, 1.55);
    }
    /// Move the target in the view plane by a drag of (dx, dy) pixels in a view `height` high.
    pub(crate) fn pan(&mut self, dx: f32, dy: f32, height: f32) {
        let view = self.view_from_world();
        let right = Vec3::new(view.x_axis.x, view.y_axis.x, view.z_axis.x);
        let up = Vec3::new(view.x_axis.y, view.y_axis.y, view.z_axis.y);
        let world_per_pixel = 2.0 * self.distance * (0.5 * self.fov_y_deg.to_radians()).tan() / height.max(1.0);
        self.target += (-dx * right + dy * up) * world_per_pixel;
    }
    /// Multiply the distance (scroll: factor < 1 moves closer).
    pub(crate) fn zoom(&mut self, factor: f32) {
        self.distance = (self.distance * factor).clamp(1e-3, 1e4);
    }
    /// Frame a sphere so it fills the view with a small margin.
    pub fn fit(&mut self, center: Vec3, radius: f32) {
        self.target = center;
        let half = 0.5 * self.fov_y_deg.to_radians();
        self.distance = 1.1 * radius.max(1e-4) / half.sin();
    }
}
