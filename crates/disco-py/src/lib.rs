//! `disco._disco`: the CPython extension under the `disco` Python package (`python/`).
//!
//! A thin skin over the `disco` library: the playtable as a batch of episodes stepped in Rust
//! ([`Playtables`]), a loaded policy, steered by DynaGuide or not, stepped one observation at a
//! time ([`PolicyCore`]), a policy server and its clients (`remote`), and the stages, each
//! called with its typed spec (`stages`). Every heavy call releases the GIL; every Rust
//! error becomes a Python exception carrying the same one-line message the command line
//! prints (bad arguments a `ValueError`, everything else a `disco.DiscoError`). The Python
//! side (gymnasium environments, observation dictionaries, progress bars) lives in
//! `python/disco/`.

mod dataset;
mod errors;
mod playtables;
mod policy;
mod progress;
mod remote;
mod stages;

use pyo3::prelude::*;

pub use errors::DiscoError;
pub use playtables::Playtables;
pub use policy::PolicyCore;

#[pymodule]
fn _disco(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("DiscoError", m.py().get_type::<DiscoError>())?;
    m.add_class::<Playtables>()?;
    m.add_class::<PolicyCore>()?;
    m.add("RemoteError", m.py().get_type::<remote::RemoteError>())?;
    m.add_class::<remote::RemoteCore>()?;
    m.add_class::<remote::SessionCore>()?;
    m.add_class::<remote::ServerCore>()?;
    m.add_class::<dataset::DatasetCore>()?;
    m.add_function(wrap_pyfunction!(dataset::write_dataset, m)?)?;
    m.add_function(wrap_pyfunction!(stages::run_stage, m)?)?;
    m.add_function(wrap_pyfunction!(stages::default_spec, m)?)?;
    m.add_function(wrap_pyfunction!(progress::set_observer, m)?)?;
    m.add_function(wrap_pyfunction!(playtables::tasks, m)?)?;
    m.add_function(wrap_pyfunction!(policy::steering_spec, m)?)?;
    m.add_function(wrap_pyfunction!(policy::sample_from_noise, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
