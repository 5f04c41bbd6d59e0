//! The stages' progress spans and report lines, handed to a Python observer (the package's
//! tqdm bars and its `disco` logger).
//!
//! The library opens a `tracing` span per long stage ([`disco::progress::Progress`]: `unit` and
//! `len` when it opens, `pos` and `message` on each update) and reports lines as events with
//! the target [`disco::progress::OUT`]. This layer turns them into calls of the observer:
//! `("open", id, len, unit)`, `("pos", id, pos)`, `("message", id, text)`, `("close", id)`
//! and `("say", None, text)`. An observer that raises is reported as unraisable and ignored:
//! a progress bar never stops a stage.

use std::fmt::Write as _;
use std::sync::{Mutex, Once};

use disco::progress::{OUT, PROGRESS};
use pyo3::prelude::*;
use pyo3::IntoPyObjectExt as _;
use tracing::field::{Field, Visit};
use tracing::span::{Attributes, Id, Record};
use tracing_subscriber::layer::{Context, Layer, SubscriberExt as _};
use tracing_subscriber::registry::LookupSpan;

/// The Python callable progress goes to (None: dropped).
static OBSERVER: Mutex<Option<Py<PyAny>>> = Mutex::new(None);

/// Sends stage progress and report lines to `observer` (None stops it). The first call
/// installs the extension's `tracing` subscriber for the process.
#[pyfunction]
#[pyo3(signature = (observer))]
pub fn set_observer(observer: Option<Py<PyAny>>) {
    static INSTALL: Once = Once::new();
    INSTALL.call_once(|| {
        let subscriber = tracing_subscriber::registry().with(Forward);
        // Another subscriber already installed (by an embedding program) keeps its place.
        let _ = tracing::subscriber::set_global_default(subscriber);
    });
    *OBSERVER.lock().unwrap_or_else(|e| e.into_inner()) = observer;
}

/// What a span or event carries that the observer is told.
#[derive(Default)]
struct Fields {
    len: Option<u64>,
    pos: Option<u64>,
    unit: Option<String>,
    message: Option<String>,
}

impl Visit for Fields {
    fn record_u64(&mut self, field: &Field, value: u64) {
        match field.name() {
            "len" => self.len = Some(value),
            "pos" => self.pos = Some(value),
            _ => {}
        }
    }

    fn record_str(&mut self, field: &Field, value: &str) {
        match field.name() {
            "unit" => self.unit = Some(value.to_string()),
            "message" => self.message = Some(value.to_string()),
            _ => {}
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            let mut text = String::new();
            let _ = write!(text, "{value:?}");
            self.message = Some(text);
        }
    }
}

/// Calls the observer, if one is set, with `args`.
fn notify(kind: &str, id: Option<u64>, rest: impl FnOnce(Python<'_>) -> Vec<Py<PyAny>>) {
    Python::attach(|py| {
        let observer = OBSERVER
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .as_ref()
            .map(|o| o.clone_ref(py));
        let Some(observer) = observer else {
            return;
        };
        let mut args: Vec<Py<PyAny>> = vec![
            kind.into_pyobject(py)
                .expect("str converts")
                .into_any()
                .unbind(),
            id.into_pyobject(py)
                .expect("int converts")
                .into_any()
                .unbind(),
        ];
        args.extend(rest(py));
        let args = pyo3::types::PyTuple::new(py, args).expect("a tuple of objects");
        if let Err(e) = observer.call1(py, args) {
            e.write_unraisable(py, Some(observer.bind(py)));
        }
    });
}

fn object<'py, T: IntoPyObject<'py>>(py: Python<'py>, value: T) -> Py<PyAny> {
    value.into_py_any(py).unwrap_or_else(|_| py.None())
}

/// The layer that forwards progress spans and report lines.
struct Forward;

impl<S: tracing::Subscriber + for<'a> LookupSpan<'a>> Layer<S> for Forward {
    fn on_new_span(&self, attrs: &Attributes<'_>, id: &Id, _: Context<'_, S>) {
        if attrs.metadata().target() != PROGRESS {
            return;
        }
        let mut f = Fields::default();
        attrs.record(&mut f);
        notify("open", Some(id.into_u64()), |py| {
            vec![object(py, f.len), object(py, f.unit)]
        });
    }

    fn on_record(&self, id: &Id, values: &Record<'_>, ctx: Context<'_, S>) {
        let progress = ctx
            .span(id)
            .is_some_and(|s| s.metadata().target() == PROGRESS);
        if !progress {
            return;
        }
        let mut f = Fields::default();
        values.record(&mut f);
        if let Some(pos) = f.pos {
            notify("pos", Some(id.into_u64()), |py| vec![object(py, pos)]);
        }
        if let Some(message) = f.message {
            notify("message", Some(id.into_u64()), |py| {
                vec![object(py, message)]
            });
        }
    }

    fn on_close(&self, id: Id, ctx: Context<'_, S>) {
        let progress = ctx
            .span(&id)
            .is_some_and(|s| s.metadata().target() == PROGRESS);
        if progress {
            notify("close", Some(id.into_u64()), |_| Vec::new());
        }
    }

    fn on_event(&self, event: &tracing::Event<'_>, _: Context<'_, S>) {
        if event.metadata().target() != OUT {
            return;
        }
        let mut f = Fields::default();
        event.record(&mut f);
        let text = f.message.unwrap_or_default();
        notify("say", None, |py| vec![object(py, text)]);
    }
}
