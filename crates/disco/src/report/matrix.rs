//! A report's rows as a matrix figure: a row per policy label, a column per task, each cell
//! coloured and labelled by one success rate (the transfer matrix of `disco multitask`).

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Result};
use plotters::prelude::*;

use super::aggregate::{find, labels_of, tasks_of};
use super::charts::{encode_png, ensure_font, DrawResult};
use super::{Metric, ReportRow};
use crate::output::write_file_atomic;

/// Pixels per matrix cell, the narrowest row-label column, and the header's height.
const CELL: (u32, u32) = (150, 44);
const MIN_LABEL_WIDTH: u32 = 320;
const HEADER: u32 = 90;
/// Text size of the labels, task names and entries, and the margin left of a row label.
const TEXT_PX: u32 = 15;
const MARGIN: u32 = 12;

/// Writes `dir/matrix_{metric}_{rule}.png`: `metric`'s mean over seeds for every (label,
/// task) of `rule`'s rows, "–" where a label was not evaluated on a task.
pub fn write_matrix(
    dir: &Path,
    title: &str,
    rows: &[ReportRow],
    rule: &str,
    metric: Metric,
) -> Result<PathBuf> {
    let (labels, tasks) = (labels_of(rows, rule), tasks_of(rows, rule));
    if labels.is_empty() {
        bail!("no rows for early stop {rule}: nothing to draw");
    }
    ensure_font()?;
    let label_width = label_width(&labels)?;
    let w = label_width + CELL.0 * tasks.len() as u32 + 20;
    let h = HEADER + CELL.1 * labels.len() as u32 + 20;
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    let caption = format!("{title}: {} (early stop {rule})", metric.title());
    draw(
        &mut rgb,
        (w, h),
        &caption,
        label_width,
        rows,
        rule,
        metric,
        &labels,
        &tasks,
    )
    .map_err(|e| anyhow!("{e}"))?;
    let path = dir.join(format!("matrix_{}_{rule}.png", metric.file_stem()));
    write_file_atomic(&path, &encode_png(&rgb, w, h)?)?;
    Ok(path)
}

/// The row labels' column: wide enough for the longest label (a conditioned merged
/// student's, such as `button_on+switch_on+drawer_close+door_left@task-id-shuffled`, runs
/// past 400 pixels, and a cut one would hide which control a row is), at least
/// [`MIN_LABEL_WIDTH`].
fn label_width(labels: &[String]) -> Result<u32> {
    let font = ("sans-serif", TEXT_PX).into_font();
    labels.iter().try_fold(MIN_LABEL_WIDTH, |w, label| {
        let (text, _) = font
            .box_size(label)
            .map_err(|e| anyhow!("measuring the label {label:?}: {e}"))?;
        Ok(w.max(text + 2 * MARGIN))
    })
}

/// White at 0, a saturated blue at 1.
fn shade(value: f64) -> RGBColor {
    let v = value.clamp(0.0, 1.0);
    let mix = |full: f64| (255.0 - (255.0 - full) * v).round() as u8;
    RGBColor(mix(33.0), mix(102.0), mix(172.0))
}

#[allow(clippy::too_many_arguments)]
fn draw(
    rgb: &mut [u8],
    size: (u32, u32),
    caption: &str,
    label_width: u32,
    rows: &[ReportRow],
    rule: &str,
    metric: Metric,
    labels: &[String],
    tasks: &[String],
) -> DrawResult {
    let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    root.fill(&WHITE)?;
    let font = |px: u32| ("sans-serif", px).into_font();
    let margin = MARGIN as i32;
    root.draw_text(caption, &font(20).into_text_style(&root), (margin, margin))?;
    let (cw, ch) = (CELL.0 as i32, CELL.1 as i32);
    let (x0, y0) = (label_width as i32, HEADER as i32);
    for (j, task) in tasks.iter().enumerate() {
        let style = font(TEXT_PX).into_text_style(&root);
        root.draw_text(task, &style, (x0 + j as i32 * cw + 8, y0 - 24))?;
    }
    for (i, label) in labels.iter().enumerate() {
        let y = y0 + i as i32 * ch;
        let style = font(TEXT_PX).into_text_style(&root);
        root.draw_text(label, &style, (margin, y + ch / 3))?;
        for (j, task) in tasks.iter().enumerate() {
            let x = x0 + j as i32 * cw;
            let (fill, text) = match find(rows, rule, label, task) {
                Some(r) => {
                    let (m, _) = metric.of(r);
                    (shade(m.mean), m.text(r.seeds.len(), 2))
                }
                None => (RGBColor(235, 235, 235), "–".to_string()),
            };
            root.draw(&Rectangle::new(
                [(x, y), (x + cw - 2, y + ch - 2)],
                fill.filled(),
            ))?;
            let ink = if fill.0 < 120 { WHITE } else { BLACK };
            let style = font(TEXT_PX).into_text_style(&root).color(&ink);
            root.draw_text(&text, &style, (x + 10, y + ch / 3))?;
        }
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_label_column_grows_to_the_longest_label() {
        ensure_font().unwrap();
        let short = vec!["button_on".to_string()];
        assert_eq!(label_width(&short).unwrap(), MIN_LABEL_WIDTH);
        let long = "button_on+switch_on+drawer_close+door_left@task-id-shuffled".to_string();
        let (text, _) = ("sans-serif", TEXT_PX).into_font().box_size(&long).unwrap();
        let w = label_width(&[short[0].clone(), long]).unwrap();
        assert!(
            text > MIN_LABEL_WIDTH && w == text + 2 * MARGIN,
            "{text} px, column {w}"
        );
    }
}
