//! The specialist learning curve: CSV (exact numbers) + SVG (success rate over a moving window).

use anyhow::Context;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::Path;
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../../../assets/DejaVuSans.ttf");

/// One online episode of the learning curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    /// Online episode index (0-based).
    pub episode: u32,
    /// Phase (or task) success of that episode.
    pub success: bool,
    /// Env steps of the episode.
    pub steps: u64,
    /// Steps the specialist owned.
    pub owned_steps: u64,
    /// Critic updates done so far.
    pub updates: u64,
}

/// Write `stem.csv` and `stem.svg`.
pub fn write(stem: &Path, title: &str, rows: &[CurveRow]) -> anyhow::Result<()> {
    let mut csv = String::from("episode,success,steps,owned_steps,updates,success_rate_20\n");
    let rate = |i: usize| {
        let lo = i.saturating_sub(19);
        let w = &rows[lo..=i];
        w.iter().filter(|r| r.success).count() as f64 / w.len() as f64
    };
    for (i, r) in rows.iter().enumerate() {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{:.4}",
            r.episode,
            u8::from(r.success),
            r.steps,
            r.owned_steps,
            r.updates,
            rate(i)
        );
    }
    let csv_path = stem.with_extension("csv");
    routerlt_data::write_atomic(&csv_path, csv.as_bytes())
        .with_context(|| format!("writing {}", csv_path.display()))?;

    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 420)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        let n = rows.len().max(1) as f64;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(0f64..n, 0f64..1.05f64)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        chart
            .configure_mesh()
            .x_desc("online episode")
            .y_desc("success rate (last 20)")
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        chart
            .draw_series(LineSeries::new((0..rows.len()).map(|i| (i as f64, rate(i))), &BLUE))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let svg_path = stem.with_extension("svg");
    routerlt_data::write_atomic(&svg_path, svg.as_bytes())
        .with_context(|| format!("writing {}", svg_path.display()))
}
