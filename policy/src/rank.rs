//! Rank statistics: how well one score orders a state's candidates like another.

/// Average ranks (ties share their mean rank).
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut r = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && v[order[j + 1]] == v[order[i]] {
            j += 1;
        }
        for &k in &order[i..=j] {
            r[k] = (i + j) as f64 / 2.0;
        }
        i = j + 1;
    }
    r
}

/// Spearman's ρ, `None` when either side is constant.
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    let (ra, rb) = (ranks(a), ranks(b));
    let n = ra.len() as f64;
    let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
    let cov: f64 = ra.iter().zip(&rb).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let va: f64 = ra.iter().map(|x| (x - ma).powi(2)).sum();
    let vb: f64 = rb.iter().map(|y| (y - mb).powi(2)).sum();
    (va > 0.0 && vb > 0.0).then(|| cov / (va * vb).sqrt())
}

/// The mean over states of the Spearman ρ between `a` and `b` within each state's `m`
/// consecutive values (states where either side is constant are left out), and how many
/// states counted.
pub fn mean_within_state(a: &[f64], b: &[f64], m: usize) -> (f64, usize) {
    let rhos: Vec<f64> = a
        .chunks(m.max(1))
        .zip(b.chunks(m.max(1)))
        .filter_map(|(x, y)| spearman(x, y))
        .collect();
    (
        rhos.iter().sum::<f64>() / rhos.len().max(1) as f64,
        rhos.len(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_of_monotone_reversed_and_tied_rankings() {
        let a = [1.0, 2.0, 3.0, 4.0];
        assert_eq!(spearman(&a, &[10.0, 20.0, 30.0, 40.0]), Some(1.0));
        assert_eq!(spearman(&a, &[4.0, 3.0, 2.0, 1.0]), Some(-1.0));
        assert_eq!(spearman(&a, &[5.0; 4]), None);
        // Ties share their mean rank: ranks (0, 1.5, 1.5, 3) against (0, 1, 2, 3).
        let r = spearman(&a, &[0.0, 1.0, 1.0, 2.0]).unwrap();
        assert!((r - 0.9486832980505138).abs() < 1e-12, "{r}");
        // −∞ (a chunk into an obstacle) ranks last.
        let r = spearman(&[f64::NEG_INFINITY, 1.0, 2.0], &[0.0, 1.0, 2.0]).unwrap();
        assert_eq!(r, 1.0);
    }

    #[test]
    fn the_within_state_mean_skips_constant_states() {
        let a = [1.0, 2.0, 3.0, 1.0, 2.0, 3.0, 5.0, 5.0, 5.0];
        let b = [1.0, 2.0, 3.0, 3.0, 2.0, 1.0, 1.0, 2.0, 3.0];
        assert_eq!(mean_within_state(&a, &b, 3), (0.0, 2));
        assert_eq!(mean_within_state(&a[..3], &b[..3], 3), (1.0, 1));
    }
}
