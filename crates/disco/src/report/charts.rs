//! The report's charts: one PNG per metric and early-stop rule, a bar per policy and task
//! with a dot per seed, drawn with a TTF font found at run time.

use std::path::PathBuf;
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use super::aggregate::{find, labels_of, tasks_of};
use super::{Metric, ReportRow, CHART_HEIGHT, CHART_MIN_WIDTH, PIXELS_PER_TASK};

/// Bar colours by label (Tableau 10): distinct, and readable with black seed dots on top.
pub(super) const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// A chart's file name inside `--out`, e.g. `strict_first-motion.png`.
pub(super) fn chart_file(metric: Metric, rule: &str) -> String {
    format!("{}_{}.png", metric.file_stem(), file_safe(rule))
}

/// Pixel size of a chart with `tasks` task groups.
pub fn chart_size(tasks: usize) -> (u32, u32) {
    (
        CHART_MIN_WIDTH.max(PIXELS_PER_TASK * tasks as u32 + 120),
        CHART_HEIGHT,
    )
}

/// A chart file name part from a rule name (rules come from JSON, so they may hold anything).
pub(super) fn file_safe(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// One rule's chart of `metric` as PNG bytes: per task a group of bars (one per label), the
/// bar the mean, a ±std error bar, and one dot per seed.
pub(super) fn chart_png(
    title: &str,
    rows: &[ReportRow],
    rule: &str,
    metric: Metric,
) -> Result<Vec<u8>> {
    let tasks = tasks_of(rows, rule);
    let (w, h) = chart_size(tasks.len());
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    draw_chart(
        &mut rgb,
        (w, h),
        &format!("{title}: {} (early stop {rule})", metric.title()),
        rows,
        rule,
        &tasks,
        metric,
    )
    .map_err(|e| anyhow!("{e}"))?;
    encode_png(&rgb, w, h)
}

pub(super) type DrawResult = std::result::Result<(), Box<dyn std::error::Error>>;

pub(super) fn draw_chart(
    rgb: &mut [u8],
    size: (u32, u32),
    caption: &str,
    rows: &[ReportRow],
    rule: &str,
    tasks: &[String],
    metric: Metric,
) -> DrawResult {
    let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    root.fill(&WHITE)?;
    // The legend gets its own strip below the chart: inside the plot it would hide bars.
    let (plot, legend) = root.split_vertically(size.1 - LEGEND_HEIGHT);
    let name_at = |x: &f64| {
        tasks
            .get(x.floor().max(0.0) as usize)
            .cloned()
            .unwrap_or_default()
    };
    // The largest size up to 22 px at which the caption fits: a long `--title` would
    // otherwise be cut at both edges.
    let mut caption_px = 22;
    while caption_px > 10
        && root
            .estimate_text_size(caption, &("sans-serif", caption_px).into_text_style(&root))?
            .0
            > size.0 - 30
    {
        caption_px -= 1;
    }
    let mut chart = ChartBuilder::on(&plot)
        .caption(caption, ("sans-serif", caption_px))
        .margin(15)
        .x_label_area_size(30)
        .y_label_area_size(60)
        .build_cartesian_2d(TaskAxis::new(tasks.len()), 0.0..1.0)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(tasks.len())
        .x_label_formatter(&name_at)
        .y_labels(11)
        .y_label_formatter(&|y| format!("{y:.1}"))
        .y_desc(metric.title())
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(TRANSPARENT)
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 16))
        .draw()?;
    let labels = labels_of(rows, rule);
    let width = 0.8 / labels.len() as f64;
    for (j, label) in labels.iter().enumerate() {
        let bars: Vec<(f64, &ReportRow)> = tasks
            .iter()
            .enumerate()
            .filter_map(|(i, t)| {
                find(rows, rule, label, t).map(|r| (i as f64 + 0.1 + j as f64 * width, r))
            })
            .collect();
        draw_bars(&mut chart, &bars, width, colour(j), metric)?;
    }
    draw_legend(&legend, &labels)?;
    root.present()?;
    Ok(())
}

/// Pixels below the chart for the legend.
pub(super) const LEGEND_HEIGHT: u32 = 30;

pub(super) fn colour(label_index: usize) -> RGBColor {
    PALETTE[label_index % PALETTE.len()]
}

/// One row of colour swatches and label names, centred.
pub(super) fn draw_legend(
    area: &DrawingArea<BitMapBackend, plotters::coord::Shift>,
    labels: &[String],
) -> DrawResult {
    let font: TextStyle = ("sans-serif", 15).into();
    let (swatch, gap) = (14i32, 28i32);
    let widths: Vec<i32> = labels
        .iter()
        .map(|l| area.estimate_text_size(l, &font).map(|(w, _)| w as i32))
        .collect::<std::result::Result<_, _>>()?;
    let total: i32 =
        widths.iter().map(|w| swatch + 6 + w).sum::<i32>() + gap * (labels.len() as i32 - 1).max(0);
    let mut x = (area.dim_in_pixel().0 as i32 - total).max(0) / 2;
    for (j, (label, w)) in labels.iter().zip(widths).enumerate() {
        area.draw(&Rectangle::new(
            [(x, 6), (x + swatch, 6 + swatch)],
            colour(j).filled(),
        ))?;
        area.draw(&Text::new(
            label.as_str(),
            (x + swatch + 6, 5),
            font.clone(),
        ))?;
        x += swatch + 6 + w + gap;
    }
    Ok(())
}

pub(super) type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<TaskAxis, RangedCoordf64>>;

/// The x axis: task `i` spans `i..i + 1` (a float axis, since bars sit at fractions of a
/// task) with its tick, and so its name, at the centre. Plotters' float axes pick round
/// numbers as ticks and have no default label formatting, hence this axis of our own.
pub(super) struct TaskAxis {
    inner: RangedCoordf64,
    tasks: usize,
}

impl TaskAxis {
    fn new(tasks: usize) -> Self {
        TaskAxis {
            inner: (0.0..tasks as f64).into(),
            tasks,
        }
    }
}

impl Ranged for TaskAxis {
    type ValueType = f64;
    type FormatOption = DefaultFormatting;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        self.inner.map(value, limit)
    }

    fn key_points<H: KeyPointHint>(&self, _hint: H) -> Vec<f64> {
        (0..self.tasks).map(|i| i as f64 + 0.5).collect()
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.inner.range()
    }
}

/// One label's bars (each given by its left edge), error bars and seed dots.
pub(super) fn draw_bars(
    chart: &mut Chart,
    bars: &[(f64, &ReportRow)],
    width: f64,
    colour: RGBColor,
    metric: Metric,
) -> DrawResult {
    let rects = bars.iter().map(|&(x, r)| {
        Rectangle::new(
            [
                (x + 0.05 * width, 0.0),
                (x + 0.95 * width, metric.of(r).0.mean),
            ],
            colour.filled(),
        )
    });
    chart.draw_series(rects)?;
    for &(x, r) in bars {
        let (m, per_seed) = metric.of(r);
        let mid = x + width / 2.0;
        let (lo, hi) = ((m.mean - m.std).max(0.0), (m.mean + m.std).min(1.0));
        let cap = width * 0.15;
        let lines = [
            vec![(mid, lo), (mid, hi)],
            vec![(mid - cap, lo), (mid + cap, lo)],
            vec![(mid - cap, hi), (mid + cap, hi)],
        ];
        chart.draw_series(
            lines
                .into_iter()
                .map(|l| PathElement::new(l, BLACK.stroke_width(2))),
        )?;
        let n = per_seed.len() as f64;
        let dots = per_seed.iter().enumerate().map(|(k, &v)| {
            Circle::new(
                (x + width * (k as f64 + 1.0) / (n + 1.0), v),
                4,
                BLACK.filled(),
            )
        });
        chart.draw_series(dots)?;
    }
    Ok(())
}

/// 8-bit RGB pixels to PNG bytes.
pub(super) fn encode_png(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>> {
    let mut bytes = Vec::new();
    let image = disco_io::ImageView::new(w as usize, h as usize, rgb);
    disco_io::encode_png(image, disco_io::PngCompression::Default, &mut bytes)?;
    Ok(bytes)
}

/// Environment variable naming the chart font (a `.ttf` file).
pub const FONT_ENV: &str = "DISCO_FONT";

/// Where DejaVu Sans lives on Debian, Arch and Fedora.
pub(super) const SYSTEM_FONTS: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// The font registered for this process (plotters keeps one global table).
pub(super) static FONT: OnceLock<PathBuf> = OnceLock::new();

/// Registers the charts' "sans-serif" font once per process. Plotters is built without
/// fontconfig/freetype (nothing to install on a fresh machine), so the font is a TTF file
/// read at run time.
pub(super) fn ensure_font() -> Result<()> {
    if FONT.get().is_some() {
        return Ok(());
    }
    let path = first_existing(&font_candidates())?;
    let bytes =
        std::fs::read(&path).with_context(|| format!("cannot read font {}", path.display()))?;
    // Plotters wants 'static font data; one font per process, so leaking it is bounded.
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).map_err(|_| {
        anyhow!(
            "{}: not a usable TrueType font (set {FONT_ENV} to another .ttf)",
            path.display()
        )
    })?;
    FONT.get_or_init(|| path);
    Ok(())
}

/// `$DISCO_FONT` (when set), then the usual DejaVu Sans paths.
pub(super) fn font_candidates() -> Vec<PathBuf> {
    let env = std::env::var_os(FONT_ENV).map(PathBuf::from);
    env.into_iter()
        .chain(SYSTEM_FONTS.iter().map(PathBuf::from))
        .collect()
}

/// The first candidate that exists, or an error listing every path tried.
pub(super) fn first_existing(candidates: &[PathBuf]) -> Result<PathBuf> {
    if let Some(found) = candidates.iter().find(|p| p.is_file()) {
        return Ok(found.clone());
    }
    let tried: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
    bail!(
        "no chart font found (tried {}); set {FONT_ENV} to a .ttf file",
        tried.join(", ")
    )
}
