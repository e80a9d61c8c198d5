//! Loss curves of the training stages: CSV (exact numbers) + SVG (a look).

use crate::pipeline::plots::register_font;
use anyhow::Context;
use plotters::prelude::*;
use std::fmt::Write as _;
use std::path::Path;

/// One named series of (step, value) points.
pub struct Series<'a> {
    /// Legend label.
    pub name: &'a str,
    /// Points.
    pub points: Vec<(f64, f64)>,
}

/// Write `stem.csv` (`step,<series…>` rows; empty cell where a series has no point) and `stem.svg` (log-y).
pub fn loss_curve(stem: &Path, title: &str, series: &[Series<'_>]) -> anyhow::Result<()> {
    let mut steps: Vec<f64> = series.iter().flat_map(|s| s.points.iter().map(|p| p.0)).collect();
    steps.sort_by(f64::total_cmp);
    steps.dedup();
    let mut csv = String::from("step");
    for s in series {
        let _ = write!(csv, ",{}", s.name);
    }
    csv.push('\n');
    for st in &steps {
        let _ = write!(csv, "{st}");
        for s in series {
            match s.points.iter().find(|p| p.0 == *st) {
                Some(p) => {
                    let _ = write!(csv, ",{}", p.1);
                }
                None => csv.push(','),
            }
        }
        csv.push('\n');
    }
    let csv_path = stem.with_extension("csv");
    routerlt_data::write_atomic(&csv_path, csv.as_bytes())
        .with_context(|| format!("writing {}", csv_path.display()))?;

    register_font();
    let svg_path = stem.with_extension("svg");
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        let all: Vec<(f64, f64)> =
            series.iter().flat_map(|s| s.points.iter().copied()).filter(|p| p.1 > 0.0).collect();
        let xmax = all.iter().map(|p| p.0).fold(1.0, f64::max);
        let ymin = all.iter().map(|p| p.1).fold(f64::INFINITY, f64::min).min(1.0) * 0.8;
        let ymax = all.iter().map(|p| p.1).fold(0.0, f64::max).max(ymin * 2.0) * 1.2;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..xmax, (ymin..ymax).log_scale())
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc("optimizer step")
            .y_desc("loss (MSE)")
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let colors = [RGBColor(0x4C, 0x72, 0xB0), RGBColor(0xDD, 0x84, 0x52), RGBColor(0x55, 0xA8, 0x68)];
        for (i, s) in series.iter().enumerate() {
            let c = colors[i % colors.len()];
            chart
                .draw_series(LineSeries::new(s.points.iter().copied().filter(|p| p.1 > 0.0), c.stroke_width(2)))
                .map_err(|e| anyhow::anyhow!("{e}"))?
                .label(s.name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    routerlt_data::write_atomic(&svg_path, svg.as_bytes())
        .with_context(|| format!("writing {}", svg_path.display()))?;
    Ok(())
}
