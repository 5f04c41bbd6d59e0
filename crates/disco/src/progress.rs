//! Progress bars in one style for every long-running command.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar over `len` items of `unit`; hidden when stderr is not a terminal (CI logs stay short).
pub fn bar(len: u64, unit: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    let template =
        format!("{{spinner}} [{{elapsed_precise}}] {{bar:40}} {{pos}}/{{len}} {unit} {{msg}}");
    pb.set_style(ProgressStyle::with_template(&template).expect("static template is valid"));
    pb
}
