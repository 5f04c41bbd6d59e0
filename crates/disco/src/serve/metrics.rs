//! The server's metrics in Prometheus' text form (OpenMetrics, through the `prometheus-client`
//! crate): calls by method and status code, rows per batched policy call, the policy call's
//! time, each chunk's server-side latency, requests waiting, episodes open.

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{exponential_buckets, Histogram};
use prometheus_client::registry::Registry;

/// The labels of one counted call.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct Call {
    method: String,
    code: String,
}

/// Every metric the server keeps.
pub struct Metrics {
    registry: Registry,
    calls: Family<Call, Counter>,
    batch_rows: Histogram,
    policy_seconds: Histogram,
    chunk_seconds: Histogram,
    waiting: Gauge,
    episodes: Gauge,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("disco_serve");
        let calls = Family::<Call, Counter>::default();
        registry.register(
            "calls",
            "Calls answered, by method and gRPC status code",
            calls.clone(),
        );
        let batch_rows = Histogram::new(exponential_buckets(1.0, 2.0, 9));
        registry.register(
            "batch_rows",
            "Rows (chunk requests) per batched policy call",
            batch_rows.clone(),
        );
        let policy_seconds = Histogram::new(exponential_buckets(0.000_25, 2.0, 16));
        registry.register(
            "policy_seconds",
            "Time of one batched policy call",
            policy_seconds.clone(),
        );
        let chunk_seconds = Histogram::new(exponential_buckets(0.000_25, 2.0, 16));
        registry.register(
            "chunk_latency_seconds",
            "From receiving an observation to its chunk being ready",
            chunk_seconds.clone(),
        );
        let waiting = Gauge::default();
        registry.register(
            "queue_waiting",
            "Chunk requests waiting for the policy",
            waiting.clone(),
        );
        let episodes = Gauge::default();
        registry.register(
            "episodes_open",
            "Episodes the server holds",
            episodes.clone(),
        );
        Self {
            registry,
            calls,
            batch_rows,
            policy_seconds,
            chunk_seconds,
            waiting,
            episodes,
        }
    }

    /// Counts one call of `method` answered with `code`.
    pub fn count(&self, method: &str, code: tonic::Code) {
        let call = Call {
            method: method.to_string(),
            code: format!("{code:?}"),
        };
        self.calls.get_or_create(&call).inc();
    }

    /// One batched policy call of `rows` rows that took `elapsed`.
    pub fn observe_batch(&self, rows: usize, elapsed: Duration) {
        self.batch_rows.observe(rows as f64);
        self.policy_seconds.observe(elapsed.as_secs_f64());
    }

    /// One chunk answered `latency` after its observation arrived.
    pub fn observe_chunk(&self, latency: Duration) {
        self.chunk_seconds.observe(latency.as_secs_f64());
    }

    /// The text a Prometheus scrape gets, with the gauges read now.
    pub fn render(&self, waiting: usize, episodes: usize) -> String {
        self.waiting.set(waiting as i64);
        self.episodes.set(episodes as i64);
        let mut text = String::new();
        prometheus_client::encoding::text::encode(&mut text, &self.registry)
            .expect("writing to a String cannot fail");
        text
    }
}

/// The content type of [`Metrics::render`]'s text.
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calls_batches_and_latencies_appear_in_the_text() {
        let m = Metrics::new();
        m.count("PredictChunk", tonic::Code::Ok);
        m.count("PredictChunk", tonic::Code::Ok);
        m.count("PredictChunk", tonic::Code::InvalidArgument);
        m.observe_batch(8, Duration::from_millis(3));
        m.observe_chunk(Duration::from_millis(4));
        let text = m.render(2, 5);
        assert!(
            text.contains(r#"disco_serve_calls_total{method="PredictChunk",code="Ok"} 2"#),
            "{text}"
        );
        assert!(text.contains(r#"code="InvalidArgument"} 1"#));
        assert!(text.contains("disco_serve_batch_rows_sum 8.0"), "{text}");
        assert!(text.contains("disco_serve_queue_waiting 2"));
        assert!(text.contains("disco_serve_episodes_open 5"));
        assert!(text.ends_with("# EOF\n"));
    }
}
