//! Per-endpoint request counts and latency percentiles over a window of recent requests:
//! what `GET /metrics` reports.

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use serde::Serialize;

/// Latencies kept per endpoint for the percentiles.
const WINDOW: usize = 4096;

#[derive(Debug, Default)]
struct Endpoint {
    requests: u64,
    /// Replies with a 4xx or 5xx status.
    errors: u64,
    /// Replies with a 5xx status: the server's own failures, not a client's bad request.
    server_errors: u64,
    recent_ms: VecDeque<f64>,
}

/// What one endpoint reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EndpointReport {
    pub requests: u64,
    pub errors: u64,
    pub server_errors: u64,
    /// Over the last requests (at most 4096).
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
}

#[derive(Debug, Default)]
pub struct Metrics {
    endpoints: BTreeMap<String, Endpoint>,
}

/// The `q` quantile (nearest rank) of sorted values.
pub(crate) fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = (q * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

impl Metrics {
    /// One reply with HTTP `status`.
    pub fn record(&mut self, path: &str, status: u16, latency: Duration) {
        let e = self.endpoints.entry(path.to_string()).or_default();
        e.requests += 1;
        e.errors += u64::from(status >= 400);
        e.server_errors += u64::from(status >= 500);
        if e.recent_ms.len() == WINDOW {
            e.recent_ms.pop_front();
        }
        e.recent_ms.push_back(latency.as_secs_f64() * 1e3);
    }

    pub fn report(&self) -> BTreeMap<String, EndpointReport> {
        self.endpoints
            .iter()
            .map(|(path, e)| {
                let mut sorted: Vec<f64> = e.recent_ms.iter().copied().collect();
                sorted.sort_by(f64::total_cmp);
                let mean = sorted.iter().sum::<f64>() / sorted.len().max(1) as f64;
                let report = EndpointReport {
                    requests: e.requests,
                    errors: e.errors,
                    server_errors: e.server_errors,
                    p50_ms: quantile(&sorted, 0.5),
                    p99_ms: quantile(&sorted, 0.99),
                    mean_ms: mean,
                };
                (path.clone(), report)
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank_over_the_window() {
        let mut m = Metrics::default();
        for ms in 1..=100 {
            let status = match ms {
                99 => 400,
                100 => 500,
                _ => 200,
            };
            m.record("/pointgoal_step", status, Duration::from_millis(ms));
        }
        let r = &m.report()["/pointgoal_step"];
        assert_eq!((r.requests, r.errors, r.server_errors), (100, 2, 1));
        assert!((r.p50_ms - 50.0).abs() < 1e-9 && (r.p99_ms - 99.0).abs() < 1e-9);
        assert!((r.mean_ms - 50.5).abs() < 1e-9);
        for _ in 0..WINDOW {
            m.record("/pointgoal_step", 200, Duration::from_millis(7));
        }
        let r = &m.report()["/pointgoal_step"];
        assert_eq!(r.requests, 100 + WINDOW as u64);
        assert!((r.p99_ms - 7.0).abs() < 1e-9);
    }
}
