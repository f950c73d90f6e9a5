//! The range sensor: `n_l` rays cast from an agent's centre against discs.

use crate::agent::Vec2;

/// Ray directions at angles 2πk/n_l, k = 0..n_l, as (cos, sin).
#[derive(Debug, Clone)]
pub struct RayFan {
    cos: Vec<f64>,
    sin: Vec<f64>,
    /// VMAS's rule (`World._cast_ray_to_sphere`) instead of skein's where they differ
    /// (inside a disc, tangents): see [`RayFan::vmas`].
    vmas: bool,
}

impl RayFan {
    /// `n_rays` rays evenly over 360°, the first at angle 0.
    pub fn new(n_rays: usize) -> Self {
        let (sin, cos) = (0..n_rays).map(|k| (2.0 * std::f64::consts::PI * k as f64 / n_rays as f64).sin_cos()).unzip();
        RayFan { cos, sin, vmas: false }
    }

    /// The same fan casting as VMAS 1.5.2's `Lidar` does (`dynamics = "vmas"`). The two
    /// differ only where a ray starts inside a disc, and at exact tangents: skein reads
    /// 0 on every ray from inside a disc; VMAS computes b - sqrt(b^2 - (|c - o|^2 - r^2))
    /// for every ray whose direction has b = (c - o) · d > 0, which is negative inside
    /// (the line meets the disc behind the origin), and ignores the disc on the others;
    /// a ray that only touches a disc (perpendicular distance = r) hits it in skein and
    /// misses it in VMAS. With the lidar seeing targets only and ρ_cov > r_target, no
    /// agent is ever inside one.
    pub fn vmas(mut self, on: bool) -> Self {
        self.vmas = on;
        self
    }

    /// Number of rays.
    pub fn len(&self) -> usize {
        self.cos.len()
    }

    /// Whether there are no rays.
    pub fn is_empty(&self) -> bool {
        self.cos.is_empty()
    }

    /// Distance along each ray from `origin` to the nearest disc, or `range` when none is
    /// hit within it; the fan is turned by `frame` = (cos θ, sin θ) (world frame: (1, 0)).
    /// A ray starting inside a disc reads 0 (under [`RayFan::vmas`], VMAS's reading, which
    /// can be negative). `out[k]` receives reading k / `range`, in [0, 1].
    pub fn cast(
        &self,
        origin: Vec2,
        frame: (f64, f64),
        range: f64,
        discs: impl Iterator<Item = (Vec2, f64)>,
        out: &mut [f32],
    ) {
        let n = self.len();
        debug_assert_eq!(out.len(), n);
        // `out` holds the nearest hit distance in metres until the final scaling.
        let best = out;
        best.iter_mut().for_each(|b| *b = range as f32);
        let (fc, fs) = frame;
        for (centre, radius) in discs {
            let rel = centre - origin;
            let dist2 = rel.norm_squared();
            let reach = range + radius;
            if dist2 > reach * reach {
                continue;
            }
            let c2 = dist2 - radius * radius;
            if c2 <= 0.0 && !self.vmas {
                best.iter_mut().for_each(|b| *b = 0.0);
                continue;
            }
            // Ray k direction d = R(frame) (cos φ_k, sin φ_k); hit when the disc's centre
            // projects ahead (b > 0) and the perpendicular offset is within the radius.
            let (lx, ly) = (rel.x * fc + rel.y * fs, -rel.x * fs + rel.y * fc);
            for k in 0..n {
                let (dc, ds) = (self.cos[k], self.sin[k]);
                let b = lx * dc + ly * ds;
                if b <= 0.0 {
                    continue;
                }
                let h = b * b - c2;
                if h < 0.0 || (self.vmas && h <= 0.0) {
                    continue;
                }
                let t = (b - h.sqrt()) as f32;
                if t < best[k] {
                    best[k] = t;
                }
            }
        }
        let inv = (1.0 / range) as f32;
        best.iter_mut().for_each(|b| *b = (*b * inv).min(1.0));
    }
}
