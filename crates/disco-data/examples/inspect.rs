//! Opens a dataset directory and prints what it holds (or the one-line error):
//!
//! ```text
//! cargo run -p disco-data --example inspect -- DATASET_DIR
//! ```

fn main() {
    let Some(dir) = std::env::args().nth(1) else {
        eprintln!("usage: inspect DATASET_DIR");
        std::process::exit(2);
    };
    let ds = match disco_data::Dataset::open(&dir) {
        Ok(ds) => ds,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    println!(
        "{}: {} episodes, {} frames, fps {}",
        dir,
        ds.num_episodes(),
        ds.num_frames(),
        ds.spec().fps
    );
    println!("tasks: {:?}", ds.tasks());
    for f in &ds.spec().features {
        let s = ds.stats().get(&f.name);
        println!(
            "  {} {} [{}]  mean[0] {:?}",
            f.name,
            f.dtype.as_str(),
            f.dim,
            s.map(|s| s.mean[0])
        );
    }
    if !ds.segment_labels().is_empty() {
        println!(
            "segments: {} over labels {:?}",
            ds.segments().len(),
            ds.segment_labels()
        );
    }
}
