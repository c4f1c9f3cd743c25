//! A robot's planar pose as a frame: robot-frame points and vectors (x forward, y left) to
//! world metres and back, with the sine and cosine taken once.

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    pub origin: [f64; 2],
    sin: f64,
    cos: f64,
}

impl Frame {
    pub fn new(origin: [f64; 2], yaw: f64) -> Frame {
        let (sin, cos) = yaw.sin_cos();
        Frame { origin, sin, cos }
    }

    /// A robot-frame vector in world axes.
    pub fn rotate(&self, v: [f64; 2]) -> [f64; 2] {
        [
            self.cos * v[0] - self.sin * v[1],
            self.sin * v[0] + self.cos * v[1],
        ]
    }

    /// A world vector in robot axes.
    pub fn unrotate(&self, v: [f64; 2]) -> [f64; 2] {
        [
            self.cos * v[0] + self.sin * v[1],
            -self.sin * v[0] + self.cos * v[1],
        ]
    }

    /// A robot-frame point in the world (summed left to right, as the data was always
    /// made, so regenerated data stays bit-identical).
    pub fn to_world(&self, p: [f64; 2]) -> [f64; 2] {
        [
            self.origin[0] + self.cos * p[0] - self.sin * p[1],
            self.origin[1] + self.sin * p[0] + self.cos * p[1],
        ]
    }

    /// A world point in the robot frame.
    pub fn to_robot(&self, p: [f64; 2]) -> [f64; 2] {
        self.unrotate([p[0] - self.origin[0], p[1] - self.origin[1]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_go_to_the_world_and_back() {
        let f = Frame::new([2.0, -1.0], std::f64::consts::FRAC_PI_2);
        // Facing +y: one metre ahead is one metre up in the world, one to the left is −x.
        let ahead = f.to_world([1.0, 0.0]);
        let left = f.to_world([0.0, 1.0]);
        assert!((ahead[0] - 2.0).abs() < 1e-12 && (ahead[1] - 0.0).abs() < 1e-12);
        assert!((left[0] - 1.0).abs() < 1e-12 && (left[1] + 1.0).abs() < 1e-12);
        for p in [[0.3, -4.0], [7.5, 2.25]] {
            let back = f.to_robot(f.to_world(p));
            assert!((back[0] - p[0]).abs() < 1e-12 && (back[1] - p[1]).abs() < 1e-12);
        }
    }
}
