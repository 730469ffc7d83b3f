//! Prometheus metrics, hand-rolled: request counts by route/method/status, a latency histogram
//! by route, and gauges for the index (filled in at scrape time from the current catalog).

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

use crate::catalog::Catalog;

const BUCKETS: [f64; 12] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0,
];

#[derive(Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    sum: f64,
    count: u64,
}

#[derive(Default)]
struct Inner {
    requests: BTreeMap<(String, String, u16), u64>,
    latency: BTreeMap<String, Histogram>,
    reloads_ok: u64,
    reloads_failed: u64,
}

/// Shared metrics registry.
#[derive(Default)]
pub struct Metrics {
    inner: Mutex<Inner>,
}

impl Metrics {
    pub fn observe(&self, route: &str, method: &str, status: u16, elapsed: Duration) {
        let Ok(mut m) = self.inner.lock() else { return };
        *m.requests
            .entry((route.to_string(), method.to_string(), status))
            .or_default() += 1;
        let h = m.latency.entry(route.to_string()).or_default();
        let s = elapsed.as_secs_f64();
        for (i, b) in BUCKETS.iter().enumerate() {
            if s <= *b {
                h.counts[i] += 1;
            }
        }
        h.sum += s;
        h.count += 1;
    }

    pub fn reload(&self, ok: bool) {
        if let Ok(mut m) = self.inner.lock() {
            if ok {
                m.reloads_ok += 1;
            } else {
                m.reloads_failed += 1;
            }
        }
    }

    /// The Prometheus text exposition.
    pub fn render(&self, catalog: &Catalog) -> String {
        let mut out = String::new();
        let Ok(m) = self.inner.lock() else {
            return out;
        };
        let esc = |s: &str| s.replace('\\', "\\\\").replace('"', "\\\"");
        out.push_str("# HELP mcrl_http_requests_total HTTP requests served.\n");
        out.push_str("# TYPE mcrl_http_requests_total counter\n");
        for ((route, method, status), n) in &m.requests {
            let _ = writeln!(
                out,
                "mcrl_http_requests_total{{route=\"{}\",method=\"{}\",status=\"{status}\"}} {n}",
                esc(route),
                esc(method)
            );
        }
        out.push_str("# HELP mcrl_http_request_duration_seconds HTTP request latency.\n");
        out.push_str("# TYPE mcrl_http_request_duration_seconds histogram\n");
        for (route, h) in &m.latency {
            let r = esc(route);
            for (b, c) in BUCKETS.iter().zip(h.counts) {
                let _ = writeln!(
                    out,
                    "mcrl_http_request_duration_seconds_bucket{{route=\"{r}\",le=\"{b}\"}} {c}"
                );
            }
            let _ = writeln!(
                out,
                "mcrl_http_request_duration_seconds_bucket{{route=\"{r}\",le=\"+Inf\"}} {}",
                h.count
            );
            let _ = writeln!(
                out,
                "mcrl_http_request_duration_seconds_sum{{route=\"{r}\"}} {}",
                h.sum
            );
            let _ = writeln!(
                out,
                "mcrl_http_request_duration_seconds_count{{route=\"{r}\"}} {}",
                h.count
            );
        }
        out.push_str("# HELP mcrl_index_vectors Vectors loaded per model and space.\n");
        out.push_str("# TYPE mcrl_index_vectors gauge\n");
        for (id, model) in &catalog.models {
            for space in ["locomotion", "scene"] {
                let _ = writeln!(
                    out,
                    "mcrl_index_vectors{{model=\"{}\",space=\"{space}\"}} {}",
                    esc(id),
                    model.ids.len()
                );
            }
        }
        out.push_str("# HELP mcrl_index_bytes Bytes held by the exact index matrices.\n");
        out.push_str("# TYPE mcrl_index_bytes gauge\n");
        let bytes: usize = catalog
            .models
            .values()
            .map(|m| m.locomotion.exact.size_bytes() + m.scene.exact.size_bytes())
            .sum();
        let _ = writeln!(out, "mcrl_index_bytes {bytes}");
        out.push_str("# HELP mcrl_triplets Triplets whose metadata is loaded.\n");
        out.push_str("# TYPE mcrl_triplets gauge\n");
        let _ = writeln!(out, "mcrl_triplets {}", catalog.triplets.metas.len());
        out.push_str(
            "# HELP mcrl_damaged_logs Logs with a damaged file (left out whole, or one model's embeddings of them).\n",
        );
        out.push_str("# TYPE mcrl_damaged_logs gauge\n");
        let logs: std::collections::BTreeSet<&str> =
            catalog.damaged.iter().map(|d| d.log_id.as_str()).collect();
        let _ = writeln!(out, "mcrl_damaged_logs {}", logs.len());
        out.push_str("# HELP mcrl_damaged_file A damaged file left out of the index (`mcrl verify` repairs it).\n");
        out.push_str("# TYPE mcrl_damaged_file gauge\n");
        for d in &catalog.damaged {
            let _ = writeln!(
                out,
                "mcrl_damaged_file{{log=\"{}\",file=\"{}\",left_out=\"{}\"}} 1",
                esc(&d.log_id),
                esc(&d.file),
                esc(&d.left_out)
            );
        }
        out.push_str("# HELP mcrl_index_generation Catalog generation (bumped on reload).\n");
        out.push_str("# TYPE mcrl_index_generation gauge\n");
        let _ = writeln!(out, "mcrl_index_generation {}", catalog.generation);
        out.push_str("# HELP mcrl_index_reloads_total Index reloads by outcome.\n");
        out.push_str("# TYPE mcrl_index_reloads_total counter\n");
        let _ = writeln!(
            out,
            "mcrl_index_reloads_total{{outcome=\"ok\"}} {}",
            m.reloads_ok
        );
        let _ = writeln!(
            out,
            "mcrl_index_reloads_total{{outcome=\"failed\"}} {}",
            m.reloads_failed
        );
        out
    }
}
