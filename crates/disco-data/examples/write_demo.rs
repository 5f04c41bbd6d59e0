//! Writes a small synthetic DiSCo-layout dataset, e.g. to check it loads in Python:
//!
//! ```text
//! cargo run -p disco-data --example write_demo -- /tmp/demo_ds
//! python scripts/check_lerobot_dataset.py /tmp/demo_ds
//! ```
//!
//! Optional arguments: the number of episodes (default 6) and the data file size limit in MB
//! (default 100; a small value makes the writer roll over to several data files).

use disco_data::{
    DatasetSpec, DatasetWriter, FeatureSpec, GoalExamples, WriteOptions, ACTION, OBS_ENV_STATE,
    OBS_STATE,
};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::env::args()
        .nth(1)
        .ok_or("usage: write_demo OUT_DIR [EPISODES [FILE_MB]]")?;
    let arg = |i: usize| std::env::args().nth(i);
    let episodes: usize = arg(2).map(|s| s.parse()).transpose()?.unwrap_or(6);
    let file_mb: u64 = arg(3).map(|s| s.parse()).transpose()?.unwrap_or(100);
    let labels = [
        "open_drawer",
        "move_slider_left",
        "push_block",
        "lift_block",
    ];
    let spec = DatasetSpec::new(30)
        .with_robot_type("disco_panda")
        .with_feature(FeatureSpec::float32(OBS_STATE, 8).with_names([
            "x",
            "y",
            "z",
            "roll",
            "pitch",
            "yaw",
            "gripper_width",
            "gripper_action",
        ]))
        .with_feature(FeatureSpec::float32(OBS_ENV_STATE, 24))
        .with_feature(
            FeatureSpec::float32(ACTION, 7)
                .with_names(["dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip"]),
        )
        .with_feature(FeatureSpec::int64("action_chunk_index", 1))
        .with_segment_labels(labels)
        .with_data_files_size_in_mb(file_mb);
    let mut writer = DatasetWriter::create_with(&dir, spec, WriteOptions { overwrite: true })?;
    let mut ep = writer.new_episode("play");
    for e in 0..episodes {
        ep.reset(if e % 3 == 2 {
            "open the drawer"
        } else {
            "play"
        });
        let len = 40 + 7 * e;
        for t in 0..len {
            if t % 20 == 0 {
                ep.begin_segment(labels[(e + t / 20) % labels.len()])?;
            }
            let phase = (e * 100 + t) as f32 * 0.05;
            let state: Vec<f32> = (0..8).map(|i| (phase + i as f32).sin()).collect();
            let env: Vec<f32> = (0..24).map(|i| (phase * 0.3 + i as f32).cos()).collect();
            let action: Vec<f32> = (0..7)
                .map(|i| 0.1 * (phase * 2.0 + i as f32).sin())
                .collect();
            ep.push_frame_with(&[&state, &env, &action], &[&[(t / 8) as i64]])?;
        }
        writer.add_episode(&ep)?;
    }
    let summary = writer.finish()?;
    println!(
        "wrote {} episodes, {} frames, {} tasks, {} segments to {}",
        summary.total_episodes,
        summary.total_frames,
        summary.total_tasks,
        summary.total_segments,
        summary.path.display()
    );
    let ds = disco_data::Dataset::open(&dir)?;
    let split = disco_data::EpisodeSplit::new(ds.num_episodes(), 0.34, 0)?;
    let goals = GoalExamples::select(&ds, &split.heldout, &[], 1, 0)?;
    println!(
        "goal examples: {}",
        goals.save_in(std::path::Path::new(&dir))?.display()
    );
    Ok(())
}
