//! Exact Euclidean distance transform (Felzenszwalb & Huttenlocher, "Distance Transforms of
//! Sampled Functions", 2012).
//!
//! The squared distance separates into a 1-D transform down every column followed by one along
//! every row; each 1-D pass is the lower envelope of parabolas rooted at the samples, which
//! takes linear time. All intermediate values are integer squared distances, so the result is
//! exact, not an approximation like chamfer masks.

/// Distance in cells from every cell centre to the nearest occupied cell centre: 0 on occupied
/// cells, `f64::INFINITY` everywhere when nothing is occupied. Row-major, `j * width + i`.
///
/// # Panics
///
/// If `occupied.len() != width * height`.
pub fn distance_transform(occupied: &[bool], width: usize, height: usize) -> Vec<f64> {
    assert_eq!(
        occupied.len(),
        width * height,
        "occupancy has {} cells, expected {width} x {height}",
        occupied.len()
    );
    let mut squared = vec![f64::INFINITY; occupied.len()];
    let mut envelope = Envelope::default();
    let mut line = Vec::with_capacity(width.max(height));
    let mut out = vec![0.0; width.max(height)];

    for i in 0..width {
        line.clear();
        line.extend((0..height).map(|j| {
            if occupied[j * width + i] {
                0.0
            } else {
                f64::INFINITY
            }
        }));
        envelope.transform(&line, &mut out[..height]);
        for (j, &d) in out[..height].iter().enumerate() {
            squared[j * width + i] = d;
        }
    }

    for row in squared.chunks_exact_mut(width.max(1)) {
        line.clear();
        line.extend_from_slice(row);
        envelope.transform(&line, row);
    }

    squared.iter_mut().for_each(|d| *d = d.sqrt());
    squared
}

/// Scratch for the 1-D lower envelope, kept across lines to avoid reallocating.
#[derive(Default)]
struct Envelope {
    /// Samples whose parabolas form the envelope, left to right.
    sites: Vec<usize>,
    /// Where each site's parabola starts to be the lowest.
    starts: Vec<f64>,
}

impl Envelope {
    /// `out[q] = min_p (q - p)² + f[p]`. Infinite samples are left out of the envelope rather
    /// than entered as parabolas, so no `inf - inf` can arise; a line of them stays infinite.
    fn transform(&mut self, f: &[f64], out: &mut [f64]) {
        self.sites.clear();
        self.starts.clear();
        for (q, &fq) in f.iter().enumerate() {
            if fq.is_infinite() {
                continue;
            }
            let mut start = f64::NEG_INFINITY;
            while let (Some(&p), Some(&p_start)) = (self.sites.last(), self.starts.last()) {
                let (pf, qf) = (p as f64, q as f64);
                let s = ((fq + qf * qf) - (f[p] + pf * pf)) / (2.0 * (qf - pf));
                if s <= p_start {
                    self.sites.pop();
                    self.starts.pop();
                } else {
                    start = s;
                    break;
                }
            }
            self.sites.push(q);
            self.starts.push(start);
        }

        if self.sites.is_empty() {
            out.fill(f64::INFINITY);
            return;
        }
        let mut k = 0;
        for (q, o) in out.iter_mut().enumerate() {
            let qf = q as f64;
            while k + 1 < self.sites.len() && self.starts[k + 1] < qf {
                k += 1;
            }
            let p = self.sites[k];
            let dq = qf - p as f64;
            *o = dq * dq + f[p];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn brute_force(occupied: &[bool], width: usize, height: usize) -> Vec<f64> {
        let mut out = vec![f64::INFINITY; occupied.len()];
        for j in 0..height {
            for i in 0..width {
                for y in 0..height {
                    for x in 0..width {
                        if occupied[y * width + x] {
                            let (dx, dy) = (i as f64 - x as f64, j as f64 - y as f64);
                            let d = (dx * dx + dy * dy).sqrt();
                            let o = &mut out[j * width + i];
                            *o = o.min(d);
                        }
                    }
                }
            }
        }
        out
    }

    fn grid() -> impl Strategy<Value = (Vec<bool>, usize, usize)> {
        (1usize..=24, 1usize..=24, 0.0f64..=1.0).prop_flat_map(|(w, h, density)| {
            // Densities at the ends give the all-free and all-occupied grids.
            let density = if density < 0.1 {
                0.0
            } else if density > 0.9 {
                1.0
            } else {
                density
            };
            (
                proptest::collection::vec(proptest::bool::weighted(density), w * h),
                Just(w),
                Just(h),
            )
        })
    }

    proptest! {
        #[test]
        fn matches_brute_force((occupied, w, h) in grid()) {
            let fast = distance_transform(&occupied, w, h);
            let slow = brute_force(&occupied, w, h);
            for (k, (a, b)) in fast.iter().zip(&slow).enumerate() {
                if b.is_infinite() {
                    prop_assert!(a.is_infinite(), "cell {k}: {a} vs inf");
                } else {
                    prop_assert!((a - b).abs() <= 1e-9, "cell {k}: {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn empty_grid_is_infinite_and_zero_size_is_empty() {
        assert!(
            distance_transform(&[false; 6], 3, 2)
                .iter()
                .all(|d| d.is_infinite())
        );
        assert!(distance_transform(&[], 0, 5).is_empty());
        assert!(distance_transform(&[], 4, 0).is_empty());
    }

    #[test]
    fn single_obstacle_gives_euclidean_distances() {
        let mut occupied = vec![false; 5 * 4];
        occupied[5 + 1] = true; // (1, 1)
        let d = distance_transform(&occupied, 5, 4);
        assert_eq!(d[5 + 1], 0.0);
        assert_eq!(d[3 * 5 + 4], 13f64.sqrt()); // (4, 3): dx 3, dy 2
        assert_eq!(d[0], 2f64.sqrt());
    }
}
