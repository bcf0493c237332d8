//! Figures: the paper's Figure 3 for our runs, and a scatter of points beside pseudo-exemplars.

use std::path::Path;

use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::{EvalError, Results};

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(127, 127, 127),
];

/// Register the embedded DejaVu Sans as plotters' `sans-serif` (once per process).
pub fn ensure_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// The marker of strategy `k`: circle, triangle, cross or square, in its colour.
fn marker<DB: DrawingBackend>(k: usize, c: RGBColor) -> DynElement<'static, DB, (i32, i32)> {
    let style = c.filled();
    match k % 4 {
        0 => Circle::new((0, 0), 4, style).into_dyn(),
        1 => TriangleMarker::new((0, 0), 5, style).into_dyn(),
        2 => Cross::new((0, 0), 4, c.stroke_width(2)).into_dyn(),
        _ => Rectangle::new([(-3, -3), (3, 3)], style).into_dyn(),
    }
}

/// The band between `lower` and `upper`, drawn at increments 1, 2, …
fn band(
    lower: impl Iterator<Item = f64>,
    upper: impl Iterator<Item = f64>,
    colour: RGBAColor,
) -> Polygon<(f64, f64)> {
    let at = |(i, y): (usize, f64)| ((i + 1) as f64, y);
    let mut points: Vec<(f64, f64)> = upper.enumerate().map(at).collect();
    let low: Vec<(f64, f64)> = lower.enumerate().map(at).collect();
    points.extend(low.into_iter().rev());
    Polygon::new(points, colour.filled())
}

/// The legend box, lower right, as every panel of Figure 3 draws it.
fn legend<'a, DB: DrawingBackend + 'a>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 13))
        .draw()?;
    Ok(())
}

/// A titled scatter panel: points `(x, y, class)`.
type Panel<'a> = (&'a str, &'a [(f64, f64, usize)]);

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    r: &Results,
    accuracy: bool,
) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let n = r
        .summaries
        .iter()
        .map(|s| s.accuracy_mean.len())
        .max()
        .unwrap_or(1)
        .max(2);
    // Nothing can exceed all the classes learned in any run: bands are clipped to that.
    let cap = if accuracy {
        1.0
    } else {
        r.runs
            .iter()
            .flat_map(|x| x.increments.iter().map(|i| i.classes_learned))
            .max()
            .unwrap_or(1)
            .max(1) as f64
    };
    let ymax = if accuracy { 1.0 } else { cap + 0.5 };
    let title = if accuracy {
        "Test accuracy per increment"
    } else {
        "Classes learned per increment"
    };
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(48)
        .build_cartesian_2d(1f64..n as f64, 0f64..ymax)?;
    let mut mesh = chart.configure_mesh();
    mesh.x_desc("increment")
        .x_labels(n.min(10))
        .x_label_formatter(&|x| format!("{}", x.round() as i64))
        .y_desc(if accuracy {
            "accuracy"
        } else {
            "classes learned"
        })
        .label_style(("sans-serif", 13));
    if !accuracy {
        mesh.y_labels(cap as usize + 1)
            .y_label_formatter(&|y| format!("{}", y.round() as i64));
    }
    mesh.draw()?;
    for (k, s) in r.summaries.iter().enumerate() {
        let c = COLORS[k % COLORS.len()];
        let (mean, std) = if accuracy {
            (&s.accuracy_mean, &s.accuracy_std)
        } else {
            (&s.classes_mean, &s.classes_std)
        };
        let xs = (1..=mean.len()).map(|i| i as f64);
        let lower = mean.iter().zip(std).map(|(m, sd)| (m - sd).max(0.0));
        let upper = mean.iter().zip(std).map(|(m, sd)| (m + sd).min(cap));
        chart.draw_series(std::iter::once(band(lower, upper, c.mix(0.18))))?;
        let label = if accuracy {
            format!(
                "{} (AIA {:.3})",
                crate::strategy_label(&s.strategy, s.diagnostic),
                s.aia_mean
            )
        } else {
            crate::strategy_label(&s.strategy, s.diagnostic)
        };
        chart
            .draw_series(LineSeries::new(
                xs.clone().zip(mean.iter().cloned()),
                c.stroke_width(2),
            ))?
            .label(label)
            .legend(move |(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new(vec![(-10, 0), (10, 0)], c.stroke_width(3))
                    + marker(k, c)
            });
        // Markers, staggered per strategy, keep overlapping curves apart.
        let every = (mean.len() / 8).max(1);
        chart.draw_series(
            xs.zip(mean.iter().cloned())
                .enumerate()
                .filter(|(i, _)| (i + k) % every == 0)
                .map(|(_, p)| EmptyElement::at(p) + marker(k, c)),
        )?;
    }
    legend(&mut chart)
}

/// The paired accuracy difference (strategy minus baseline) per increment, with its 95% band.
fn paired_panel<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, r: &Results) -> DrawResult
where
    DB::ErrorType: 'static,
{
    let n = r
        .comparisons
        .iter()
        .map(|c| c.accuracy.len())
        .max()
        .unwrap_or(1)
        .max(2);
    let bound = |p: &crate::PairedDifference| {
        p.ci95
            .map_or(p.mean.abs(), |[lo, hi]| lo.abs().max(hi.abs()))
    };
    let ymax = r
        .comparisons
        .iter()
        .flat_map(|c| c.accuracy.iter().map(bound))
        .fold(0.02, f64::max)
        .min(1.0)
        * 1.05;
    let baseline = &r.comparisons[0].baseline;
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!("Accuracy minus {baseline} (paired, 95% CI)"),
            ("sans-serif", 20),
        )
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(1f64..n as f64, -ymax..ymax)?;
    chart
        .configure_mesh()
        .x_desc("increment")
        .x_labels(n.min(10))
        .x_label_formatter(&|x| format!("{}", x.round() as i64))
        .y_desc("accuracy difference")
        .label_style(("sans-serif", 13))
        .draw()?;
    chart.draw_series(LineSeries::new(
        [(1.0, 0.0), (n as f64, 0.0)],
        BLACK.stroke_width(1),
    ))?;
    for c in &r.comparisons {
        let k = r
            .summaries
            .iter()
            .position(|s| s.strategy == c.strategy)
            .unwrap_or(0);
        let col = COLORS[k % COLORS.len()];
        let xs = (1..=c.accuracy.len()).map(|i| i as f64);
        let ci = |p: &crate::PairedDifference| p.ci95.unwrap_or([p.mean, p.mean]);
        let lower = c.accuracy.iter().map(|p| ci(p)[0].max(-ymax));
        let upper = c.accuracy.iter().map(|p| ci(p)[1].min(ymax));
        chart.draw_series(std::iter::once(band(lower, upper, col.mix(0.15))))?;
        chart
            .draw_series(LineSeries::new(
                xs.zip(c.accuracy.iter().map(|p| p.mean)),
                col.stroke_width(2),
            ))?
            .label(format!(
                "{} (ΔAIA {:+.3})",
                crate::strategy_label(&c.strategy, c.diagnostic),
                c.aia.mean
            ))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(3)));
    }
    legend(&mut chart)
}

/// Figure size: two panels, three with paired comparisons.
fn size(r: &Results) -> (u32, u32) {
    if r.comparisons.is_empty() {
        (1280, 520)
    } else {
        (1920, 520)
    }
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, r: &Results) -> DrawResult
where
    DB::ErrorType: 'static,
{
    root.fill(&WHITE)?;
    let (a, rest) = root.split_horizontally(640);
    let (b, c) = rest.split_horizontally(640);
    panel(&a, r, true)?;
    panel(&b, r, false)?;
    if !r.comparisons.is_empty() {
        paired_panel(&c, r)?;
    }
    root.present()?;
    Ok(())
}

/// Draw into `path` through [`curio_core::write_atomic_with`].
fn written(path: &Path, draw: impl FnOnce(&Path) -> DrawResult) -> Result<(), EvalError> {
    curio_core::write_atomic_with(path, |tmp| {
        draw(tmp).map_err(|e| std::io::Error::other(e.to_string()))
    })
    .map_err(|e| EvalError::Write {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Write `STEM.png` and `STEM.svg`: accuracy and classes learned per increment, mean with a
/// standard-deviation band, one colour per strategy, average incremental accuracy in the legend;
/// and, when there are comparisons, each strategy's paired accuracy difference from the baseline
/// with its 95% band.
pub fn figure3(r: &Results, stem: &Path) -> Result<(), EvalError> {
    ensure_font();
    let png = stem.with_extension("png");
    let svg = stem.with_extension("svg");
    written(&png, |tmp| {
        draw(BitMapBackend::new(tmp, size(r)).into_drawing_area(), r)
    })?;
    written(&svg, |tmp| {
        draw(SVGBackend::new(tmp, size(r)).into_drawing_area(), r)
    })?;
    Ok(())
}

/// Two scatter plots side by side (e.g. original 2-D points and pseudo-exemplars), coloured by
/// class, with axis labels `axes` and a legend naming class `c` as `classes[c]`, written as PNG
/// and SVG at `stem`.
pub fn scatter_pair(
    stem: &Path,
    left: (&str, &[(f64, f64, usize)]),
    right: (&str, &[(f64, f64, usize)]),
    axes: (&str, &str),
    classes: &[String],
) -> Result<(), EvalError> {
    ensure_font();
    let all: Vec<&(f64, f64, usize)> = left.1.iter().chain(right.1).collect();
    let (x0, x1) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.0), b.max(p.0))
        });
    let (y0, y1) = all
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.1), b.max(p.1))
        });
    fn draw_pair<DB: DrawingBackend>(
        root: DrawingArea<DB, Shift>,
        parts: [Panel<'_>; 2],
        range: (f64, f64, f64, f64),
        axes: (&str, &str),
        classes: &[String],
    ) -> DrawResult
    where
        DB::ErrorType: 'static,
    {
        root.fill(&WHITE)?;
        let (a, b) = root.split_horizontally(600);
        for (area, (title, pts)) in [a, b].iter().zip(parts) {
            let mut chart = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(36)
                .y_label_area_size(48)
                .build_cartesian_2d(range.0..range.1, range.2..range.3)?;
            chart
                .configure_mesh()
                .x_desc(axes.0)
                .y_desc(axes.1)
                .label_style(("sans-serif", 12))
                .draw()?;
            let n_classes = pts.iter().map(|p| p.2 + 1).max().unwrap_or(0);
            for k in 0..n_classes {
                let col = COLORS[k % COLORS.len()];
                let name = classes
                    .get(k)
                    .cloned()
                    .unwrap_or_else(|| format!("class {k}"));
                chart
                    .draw_series(
                        pts.iter()
                            .filter(|p| p.2 == k)
                            .map(|&(x, y, _)| Circle::new((x, y), 1, col.mix(0.6).filled())),
                    )?
                    .label(name)
                    .legend(move |(x, y)| Circle::new((x, y), 4, col.filled()));
            }
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 13))
                .draw()?;
        }
        root.present()?;
        Ok(())
    }
    let pad = 0.05 * ((x1 - x0).max(y1 - y0)).max(1e-9);
    let range = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
    written(&stem.with_extension("png"), |tmp| {
        let area = BitMapBackend::new(tmp, (1200, 560)).into_drawing_area();
        draw_pair(area, [left, right], range, axes, classes)
    })?;
    written(&stem.with_extension("svg"), |tmp| {
        let area = SVGBackend::new(tmp, (1200, 560)).into_drawing_area();
        draw_pair(area, [left, right], range, axes, classes)
    })?;
    Ok(())
}
