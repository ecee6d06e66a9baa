//! Bird's-eye PNG renderings of clouds, for eyes rather than metrics.

use std::path::Path;

use plotters::prelude::*;

use crate::cloud::PointCloud;
use crate::error::{Error, Result};

/// How to colour points.
#[derive(Debug, Clone, Copy)]
pub enum Colouring<'a> {
    /// By height, over [lo, hi] metres.
    Height(f32, f32),
    /// By a per-point value in [0, 1] (a ground probability, say).
    Values(&'a [f32]),
}

/// A perceptual-ish ramp from dark blue through green to yellow.
pub fn ramp(v: f32) -> RGBColor {
    let v = v.clamp(0.0, 1.0);
    let stops = [
        (0.0, [48, 18, 59]),
        (0.25, [50, 120, 220]),
        (0.5, [30, 190, 150]),
        (0.75, [170, 220, 50]),
        (1.0, [250, 230, 30]),
    ];
    let k = stops
        .iter()
        .rposition(|s| s.0 <= v)
        .unwrap_or(0)
        .min(stops.len() - 2);
    let (a, b) = (stops[k], stops[k + 1]);
    let f = (v - a.0) / (b.0 - a.0);
    let c = |i: usize| (a.1[i] as f32 + (b.1[i] as f32 - a.1[i] as f32) * f) as u8;
    RGBColor(c(0), c(1), c(2))
}

/// Renders clouds side by side, each over ±`half_extent` metres around the
/// sensor, `px` pixels square, x up the image (forward) and y to the left.
pub fn render_bev(
    path: &Path,
    panels: &[(&PointCloud, Colouring<'_>)],
    half_extent: f32,
    px: u32,
) -> Result<()> {
    let fail = |e: String| Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let root = BitMapBackend::new(path, (px * panels.len() as u32, px)).into_drawing_area();
    root.fill(&BLACK).map_err(|e| fail(e.to_string()))?;
    let areas = root.split_evenly((1, panels.len().max(1)));
    for (area, (cloud, colouring)) in areas.iter().zip(panels) {
        let scale = px as f32 / (2.0 * half_extent);
        // draw low points first so that tall structure stays visible
        let mut order: Vec<usize> = (0..cloud.len()).collect();
        order.sort_by(|&a, &b| cloud.points[a][2].total_cmp(&cloud.points[b][2]));
        for i in order {
            let p = cloud.points[i];
            let (u, v) = ((half_extent - p[1]) * scale, (half_extent - p[0]) * scale);
            if u < 0.0 || v < 0.0 || u >= px as f32 || v >= px as f32 {
                continue;
            }
            let c = match colouring {
                Colouring::Height(lo, hi) => ramp((p[2] - lo) / (hi - lo)),
                Colouring::Values(vals) => ramp(vals.get(i).copied().unwrap_or(0.0)),
            };
            area.draw_pixel((u as i32, v as i32), &c)
                .map_err(|e| fail(e.to_string()))?;
        }
        // the sensor, as a white cross
        let m = (px / 2) as i32;
        for d in -4..=4 {
            area.draw_pixel((m + d, m), &WHITE)
                .map_err(|e| fail(e.to_string()))?;
            area.draw_pixel((m, m + d), &WHITE)
                .map_err(|e| fail(e.to_string()))?;
        }
    }
    root.present().map_err(|e| fail(e.to_string()))?;
    Ok(())
}

/// Registers a system sans-serif font for captions, once, if one exists.
fn font_available() -> bool {
    static FONT: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FONT.get_or_init(|| {
        let candidates = [
            "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/dejavu/DejaVuSans.ttf",
            "/usr/share/fonts/TTF/DejaVuSans.ttf",
        ];
        candidates.iter().any(|p| {
            std::fs::read(p).ok().is_some_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
        })
    })
}

/// Plots precision (y) against recall (x) for named curves.
pub fn render_pr_curves(path: &Path, title: &str, curves: &[(&str, &[(f64, f64)])]) -> Result<()> {
    let legend = SeriesLabelPosition::LowerLeft;
    render_curves(
        path,
        title,
        ("recall", "precision"),
        curves,
        (false, legend),
    )
}

/// A reliability diagram: per variant, the share of successes among the
/// answers in each confidence bin, against the bin's confidence, with the
/// diagonal a calibrated confidence would follow. `bins` are the (count,
/// successes) of ten equal bins over [0, 1]; empty bins are left out.
pub fn render_reliability(
    path: &Path,
    title: &str,
    variants: &[(&str, &[(usize, usize)])],
) -> Result<()> {
    let curves: Vec<(String, Vec<(f64, f64)>)> = variants
        .iter()
        .map(|(name, bins)| {
            let pts = bins
                .iter()
                .enumerate()
                .filter(|(_, b)| b.0 > 0)
                .map(|(k, b)| {
                    (
                        (k as f64 + 0.5) / bins.len() as f64,
                        b.1 as f64 / b.0 as f64,
                    )
                })
                .collect();
            (name.to_string(), pts)
        })
        .collect();
    let diagonal = [(0.0, 0.0), (1.0, 1.0)];
    let mut refs: Vec<(&str, &[(f64, f64)])> = vec![("calibrated", &diagonal)];
    refs.extend(curves.iter().map(|(n, p)| (n.as_str(), p.as_slice())));
    let legend = SeriesLabelPosition::UpperLeft;
    render_curves(
        path,
        title,
        ("confidence", "share of successes"),
        &refs,
        (true, legend),
    )
}

/// Line plots over the unit square (markers on each point if `points`).
fn render_curves(
    path: &Path,
    title: &str,
    (x_desc, y_desc): (&str, &str),
    curves: &[(&str, &[(f64, f64)])],
    (points, legend): (bool, SeriesLabelPosition),
) -> Result<()> {
    let axes = (0f64..1f64, 0f64..1.02f64);
    render_plot(
        path,
        title,
        (x_desc, y_desc),
        curves,
        (points, legend),
        axes,
    )
}

/// Training losses against steps, each series on the same axes.
pub fn render_loss_curves(
    path: &Path,
    title: &str,
    curves: &[(&str, &[(f64, f64)])],
) -> Result<()> {
    let all = || curves.iter().flat_map(|c| c.1.iter());
    let x_max = all().map(|p| p.0).fold(1.0, f64::max);
    let y_max = all()
        .map(|p| p.1)
        .filter(|v| v.is_finite())
        .fold(1e-6, f64::max);
    let legend = SeriesLabelPosition::UpperRight;
    let axes = (0f64..x_max, 0f64..y_max * 1.05);
    render_plot(path, title, ("step", "loss"), curves, (false, legend), axes)
}

fn render_plot(
    path: &Path,
    title: &str,
    (x_desc, y_desc): (&str, &str),
    curves: &[(&str, &[(f64, f64)])],
    (points, legend): (bool, SeriesLabelPosition),
    (x_range, y_range): (std::ops::Range<f64>, std::ops::Range<f64>),
) -> Result<()> {
    let fail = |e: String| Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let text = font_available();
    let root = BitMapBackend::new(path, (720, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(e.to_string()))?;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if text {
        builder
            .caption(title, ("sans-serif", 22))
            .x_label_area_size(40)
            .y_label_area_size(50);
    }
    let mut chart = builder
        .build_cartesian_2d(x_range, y_range)
        .map_err(|e| fail(e.to_string()))?;
    if text {
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .draw()
            .map_err(|e| fail(e.to_string()))?;
    }
    let palette = [
        RGBColor(31, 119, 180),
        RGBColor(255, 127, 14),
        RGBColor(44, 160, 44),
        RGBColor(214, 39, 40),
        RGBColor(148, 103, 189),
    ];
    for (k, (name, pts)) in curves.iter().enumerate() {
        let colour = palette[k % palette.len()];
        let series = chart
            .draw_series(LineSeries::new(pts.iter().copied(), colour.stroke_width(2)))
            .map_err(|e| fail(e.to_string()))?;
        if text {
            series.label(*name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
            });
        }
        if points {
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                .map_err(|e| fail(e.to_string()))?;
        }
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(legend)
            .draw()
            .map_err(|e| fail(e.to_string()))?;
    }
    root.present().map_err(|e| fail(e.to_string()))?;
    Ok(())
}

/// A map's track (grey) and query positions coloured by what became of
/// them (`classes` names each colour: green, orange, red), on equal axes.
pub fn render_track_outcomes(
    path: &Path,
    title: &str,
    track: &[(f64, f64)],
    queries: &[(f64, f64, usize)],
    classes: [&str; 3],
) -> Result<()> {
    let fail = |e: String| Error::Io {
        path: path.to_path_buf(),
        source: std::io::Error::other(e),
    };
    let all = track
        .iter()
        .copied()
        .chain(queries.iter().map(|&(x, y, _)| (x, y)));
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for (x, y) in all {
        (lo[0], lo[1], hi[0], hi[1]) = (lo[0].min(x), lo[1].min(y), hi[0].max(x), hi[1].max(y));
    }
    if lo[0] > hi[0] {
        (lo, hi) = ([0.0; 2], [1.0; 2]);
    }
    // equal axes: the larger extent, centred, plus a margin
    let half = ((hi[0] - lo[0]).max(hi[1] - lo[1]) / 2.0 + 10.0).max(1.0);
    let c = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let text = font_available();
    let root = BitMapBackend::new(path, (800, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| fail(e.to_string()))?;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if text {
        builder
            .caption(title, ("sans-serif", 20))
            .x_label_area_size(40)
            .y_label_area_size(50);
    }
    let mut chart = builder
        .build_cartesian_2d(c[0] - half..c[0] + half, c[1] - half..c[1] + half)
        .map_err(|e| fail(e.to_string()))?;
    if text {
        chart
            .configure_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .draw()
            .map_err(|e| fail(e.to_string()))?;
    }
    chart
        .draw_series(LineSeries::new(
            track.iter().copied(),
            RGBColor(160, 160, 160).stroke_width(3),
        ))
        .map_err(|e| fail(e.to_string()))?;
    let colours = [
        RGBColor(44, 160, 44),
        RGBColor(255, 127, 14),
        RGBColor(214, 39, 40),
    ];
    for (k, name) in classes.iter().enumerate() {
        let colour = colours[k];
        let series = chart
            .draw_series(
                queries
                    .iter()
                    .filter(|q| q.2 == k)
                    .map(|&(x, y, _)| Circle::new((x, y), 3, colour.filled())),
            )
            .map_err(|e| fail(e.to_string()))?;
        if text {
            series
                .label(*name)
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, colour.filled()));
        }
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| fail(e.to_string()))?;
    }
    root.present().map_err(|e| fail(e.to_string()))
}
