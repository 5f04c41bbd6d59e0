//! What a long-running stage tells the person running it: its progress, and report lines.
//!
//! Stages never print. A report line ("wrote …", "done already", a results table) is a
//! `tracing` event with the target [`OUT`], made by [`say!`](crate::say); the `disco` binary
//! writes those events' messages to stdout, one line each, and nothing else there. A program
//! that uses the library sees them only through a subscriber of its own (silence by default),
//! and a closed stdout (`disco eval … | head -1`) costs the binary its output, never its work.

use std::fmt::Write as _;
use std::io::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};

use indicatif::ProgressStyle;
use tracing::field::{Field, Visit};
use tracing_indicatif::span_ext::IndicatifSpanExt as _;
use tracing_subscriber::filter::{filter_fn, FilterFn};
use tracing_subscriber::layer::{Context, Layer};

/// The `tracing` target of report lines ([`say!`](crate::say)).
pub const OUT: &str = "disco::out";

/// Reports one line to the person running a stage: `say!("wrote {}", path.display())`.
/// Takes `format!`'s arguments; a multi-line message is one event.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {
        ::tracing::info!(target: $crate::progress::OUT, "{}", ::std::format_args!($($arg)*))
    };
}

/// The `tracing` target of progress spans ([`Progress`]).
pub const PROGRESS: &str = "disco::progress";

/// A stage's progress over `len` items of `unit`: a `tracing` span with the target
/// [`PROGRESS`], which the `disco` binary draws as a bar on stderr (tracing-indicatif; hidden
/// when stderr is not a terminal, so CI logs stay short). A program using the library follows
/// it through a layer of its own: the span carries `unit` and `len` when it opens and records
/// `pos` and `message` on every update (`Layer::on_record`), which is all a tqdm bar or a
/// notebook widget needs. The bar ends when this is dropped.
pub struct Progress {
    span: tracing::Span,
    pos: AtomicU64,
}

impl Progress {
    pub fn new(len: u64, unit: &str) -> Self {
        let span = tracing::info_span!(
            target: PROGRESS,
            "progress",
            unit,
            len,
            pos = 0u64,
            message = tracing::field::Empty
        );
        let template =
            format!("{{spinner}} [{{elapsed_precise}}] {{bar:40}} {{pos}}/{{len}} {unit} {{msg}}");
        span.pb_set_style(
            &ProgressStyle::with_template(&template).expect("static template is valid"),
        );
        span.pb_set_length(len);
        span.pb_start();
        Self {
            span,
            pos: AtomicU64::new(0),
        }
    }

    pub fn set_position(&self, position: u64) {
        self.pos.store(position, Ordering::Relaxed);
        self.span.record("pos", position);
        self.span.pb_set_position(position);
    }

    pub fn inc(&self, delta: u64) {
        let position = self.pos.fetch_add(delta, Ordering::Relaxed) + delta;
        self.span.record("pos", position);
        self.span.pb_inc(delta);
    }

    pub fn set_message(&self, message: &str) {
        self.span.record("message", message);
        self.span.pb_set_message(message);
    }
}

/// A `tracing` layer that writes the message of each report line ([`say!`](crate::say)) to
/// stdout, one line each, and ignores every other event. A failed write (a closed pipe) is
/// dropped: the stage's files matter more than its printout.
pub struct ReportLines;

impl ReportLines {
    /// The layer with the filter that gives it report lines only.
    pub fn layer<S: tracing::Subscriber + for<'a> tracing_subscriber::registry::LookupSpan<'a>>(
    ) -> tracing_subscriber::filter::Filtered<Self, FilterFn, S> {
        ReportLines.with_filter(filter_fn(|meta| meta.target() == OUT))
    }
}

impl<S: tracing::Subscriber> Layer<S> for ReportLines {
    fn on_event(&self, event: &tracing::Event<'_>, _ctx: Context<'_, S>) {
        let mut line = Message(String::new());
        event.record(&mut line);
        line.0.push('\n');
        let _ = std::io::stdout().lock().write_all(line.0.as_bytes());
    }
}

/// Collects an event's `message` field.
struct Message(String);

impl Visit for Message {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let _ = write!(self.0, "{value:?}");
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::{Arc, Mutex};

    use tracing::span::{Attributes, Record};
    use tracing_subscriber::layer::SubscriberExt as _;

    use super::*;

    /// What a library user's layer sees of a [`Progress`]: `(field, value)` in order.
    #[derive(Clone, Default)]
    struct Seen(Arc<Mutex<Vec<(String, String)>>>);

    impl Visit for Seen {
        fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
            let value = format!("{value:?}");
            self.0
                .lock()
                .unwrap()
                .push((field.name().to_string(), value));
        }
    }

    impl<S: tracing::Subscriber> Layer<S> for Seen {
        fn on_new_span(&self, attrs: &Attributes<'_>, _: &tracing::Id, _: Context<'_, S>) {
            attrs.record(&mut self.clone());
        }

        fn on_record(&self, _: &tracing::Id, values: &Record<'_>, _: Context<'_, S>) {
            values.record(&mut self.clone());
        }
    }

    #[test]
    fn a_layer_of_its_own_follows_length_position_and_message() {
        let seen = Seen::default();
        let subscriber = tracing_subscriber::registry().with(seen.clone());
        tracing::subscriber::with_default(subscriber, || {
            let p = Progress::new(4, "episodes");
            p.inc(1);
            p.set_position(3);
            p.set_message("strict 2/3");
            p.inc(1);
        });
        let seen = seen.0.lock().unwrap().clone();
        let got: Vec<(&str, &str)> = seen.iter().map(|(f, v)| (f.as_str(), v.as_str())).collect();
        assert_eq!(
            got,
            [
                ("unit", "\"episodes\""),
                ("len", "4"),
                ("pos", "0"),
                ("pos", "1"),
                ("pos", "3"),
                ("message", "\"strict 2/3\""),
                ("pos", "4"),
            ]
        );
    }
}
