//! The specialist learning-curve figure (`curve.svg` beside `curve.csv`): phase success over the last 20
//! episodes with the validation points, critic loss, Q, the actor's deviation from the reference, the λ
//! schedules and the realized update-to-data ratio — the panels a practitioner reads to see a collapse coming.

use anyhow::Context;
use plotters::prelude::*;
use routerlt_learn::specialist::training::CurveRow;
use std::path::Path;

type Series = Vec<(f64, f64)>;

fn panel(
    area: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>,
    title: &str,
    lines: &[(&str, Series, RGBColor)],
    points: &[(f64, f64)],
    n: f64,
) -> anyhow::Result<()> {
    let ys = lines.iter().flat_map(|(_, s, _)| s.iter().map(|p| p.1)).chain(points.iter().map(|p| p.1));
    let (mut lo, mut hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| (lo.min(y), hi.max(y)));
    if !lo.is_finite() || !hi.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        (lo, hi) = (lo - 0.5, hi + 0.5);
    }
    let pad = 0.05 * (hi - lo);
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 14))
        .margin(6)
        .x_label_area_size(24)
        .y_label_area_size(48)
        .build_cartesian_2d(0f64..n.max(1.0), (lo - pad)..(hi + pad))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("online episode")
        .label_style(("sans-serif", 10))
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for (name, s, color) in lines {
        chart
            .draw_series(LineSeries::new(s.iter().copied(), color))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], *color));
    }
    if !points.is_empty() {
        chart
            .draw_series(points.iter().map(|&p| Circle::new(p, 3, RED.filled())))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label("validation (deterministic)")
            .legend(|(x, y)| Circle::new((x + 7, y), 3, RED.filled()));
    }
    if lines.len() > 1 || !points.is_empty() {
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 10))
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok(())
}

/// Draw `stem.svg` from the curve rows.
pub fn draw(stem: &Path, title: &str, rows: &[CurveRow]) -> anyhow::Result<()> {
    crate::pipeline::plots::register_font();
    let series = |f: &dyn Fn(&CurveRow) -> f64| -> Series {
        rows.iter().map(|r| (f64::from(r.episode), f(r))).filter(|p| p.1.is_finite()).collect()
    };
    let rate: Series = (0..rows.len())
        .map(|i| {
            let w = &rows[i.saturating_sub(19)..=i];
            (f64::from(rows[i].episode), w.iter().filter(|r| r.success).count() as f64 / w.len() as f64)
        })
        .collect();
    let val: Vec<(f64, f64)> =
        rows.iter().filter_map(|r| r.val_success.map(|v| (f64::from(r.episode), v))).collect();
    let n = rows.len() as f64;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (1080, 620)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        let root = root.titled(title, ("sans-serif", 18)).map_err(|e| anyhow::anyhow!("{e}"))?;
        let areas = root.split_evenly((2, 3));
        panel(&areas[0], "success rate (last 20 online episodes)", &[("online", rate, BLUE)], &val, n)?;
        panel(&areas[1], "critic loss", &[("critic", series(&|r| r.critic_loss), BLUE)], &[], n)?;
        panel(
            &areas[2],
            "Q₁",
            &[("Q₁(s, a) batch", series(&|r| r.q_mean), BLUE), ("Q₁(s, â) actor", series(&|r| r.actor_q), GREEN)],
            &[],
            n,
        )?;
        panel(
            &areas[3],
            "actor deviation ‖μ − ã‖² / (C·d_a)",
            &[("deviation", series(&|r| r.actor_deviation), BLUE)],
            &[],
            n,
        )?;
        panel(
            &areas[4],
            "λ schedules",
            &[
                ("λ_Q", series(&|r| f64::from(r.lambda_q)), BLUE),
                ("λ_ref", series(&|r| f64::from(r.lambda_ref)), GREEN),
            ],
            &[],
            n,
        )?;
        panel(
            &areas[5],
            "realized UTD (updates / stored transition)",
            &[("UTD", series(&|r| r.realized_utd), BLUE)],
            &[],
            n,
        )?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    let svg_path = stem.with_extension("svg");
    routerlt_data::write_atomic(&svg_path, svg.as_bytes())
        .with_context(|| format!("writing {}", svg_path.display()))
}
