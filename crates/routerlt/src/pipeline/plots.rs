//! Report plots (SVG + PNG): stage survival with Wilson whiskers, the controller-ownership timeline of an
//! episode with camera frames at each switch, and learning curves.

use plotters::coord::Shift;
use plotters::prelude::*;
use routerlt_core::{ControllerId, Image};
use std::path::{Path, PathBuf};
use std::sync::Once;

static FONT: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Register the bundled sans-serif font with plotters (once per process); every figure of the pipeline draws
/// text with it.
pub(crate) fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The font ships inside the binary, so registration cannot fail at run time.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(0x4C, 0x72, 0xB0),
    RGBColor(0xDD, 0x84, 0x52),
    RGBColor(0x55, 0xA8, 0x68),
    RGBColor(0xC4, 0x4E, 0x52),
    RGBColor(0x81, 0x72, 0xB3),
    RGBColor(0x93, 0x78, 0x60),
    RGBColor(0xDA, 0x8B, 0xC3),
    RGBColor(0x8C, 0x8C, 0x8C),
];

/// Colour of a controller in every plot (VLA blue, π_1 orange, π_2 green, …).
pub fn controller_color(c: ControllerId) -> RGBColor {
    PALETTE[c.index() % PALETTE.len()]
}

type Res = anyhow::Result<()>;

fn e<E: std::fmt::Display>(err: E) -> anyhow::Error {
    anyhow::anyhow!("plot: {err}")
}

/// Render `draw` to `stem.svg` and `stem.png`.
macro_rules! svg_and_png {
    ($stem:expr, $size:expr, $draw:ident ( $($arg:expr),* )) => {{
        register_font();
        let svg = $stem.with_extension("svg");
        let png = $stem.with_extension("png");
        {
            let root = SVGBackend::new(&svg, $size).into_drawing_area();
            root.fill(&WHITE).map_err(e)?;
            $draw(&root, false, $($arg),*)?;
            root.present().map_err(e)?;
        }
        {
            let root = BitMapBackend::new(&png, $size).into_drawing_area();
            root.fill(&WHITE).map_err(e)?;
            $draw(&root, true, $($arg),*)?;
            root.present().map_err(e)?;
        }
        Ok(vec![svg, png])
    }};
}

/// One method's stage counts: `(stage name, successes, trials)` in stage order.
pub struct SurvivalSeries {
    /// Method label.
    pub label: String,
    /// Stages in order.
    pub stages: Vec<(String, u64, u64)>,
}

fn draw_survival<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    _png: bool,
    title: &str,
    series: &[SurvivalSeries],
) -> Res {
    let stage_names: Vec<String> =
        series.first().map(|s| s.stages.iter().map(|x| x.0.clone()).collect()).unwrap_or_default();
    let n = stage_names.len().max(1) as f64;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 20))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(48)
        .build_cartesian_2d(-0.5f64..n - 0.5, 0f64..100f64)
        .map_err(e)?;
    let names = stage_names.clone();
    chart
        .configure_mesh()
        .x_labels(stage_names.len().max(1))
        .x_label_formatter(&move |x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc("success (%) with Wilson 95 % CI")
        .draw()
        .map_err(e)?;
    let m = series.len().max(1) as f64;
    for (si, s) in series.iter().enumerate() {
        let color = PALETTE[si % PALETTE.len()];
        let dx = (si as f64 - (m - 1.0) / 2.0) * 0.6 / m;
        let pts: Vec<(f64, f64)> = s
            .stages
            .iter()
            .enumerate()
            .map(|(i, &(_, k, n))| (i as f64 + dx, 100.0 * routerlt_core::metrics::rate(k, n)))
            .collect();
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
            .map_err(e)?
            .label(&s.label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color.stroke_width(2)));
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, color.filled()))).map_err(e)?;
        for (i, &(_, k, n)) in s.stages.iter().enumerate() {
            if let Some((lo, hi)) = routerlt_core::metrics::wilson95(k, n) {
                let x = i as f64 + dx;
                chart
                    .draw_series(std::iter::once(PathElement::new(
                        vec![(x, lo * 100.0), (x, hi * 100.0)],
                        color.stroke_width(1),
                    )))
                    .map_err(e)?;
                for y in [lo * 100.0, hi * 100.0] {
                    chart
                        .draw_series(std::iter::once(PathElement::new(
                            vec![(x - 0.03, y), (x + 0.03, y)],
                            color.stroke_width(1),
                        )))
                        .map_err(e)?;
                }
            }
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(e)?;
    Ok(())
}

/// Stage survival: success per stage with Wilson 95 % whiskers, one line per method.
pub fn stage_survival(stem: &Path, title: &str, series: &[SurvivalSeries]) -> anyhow::Result<Vec<PathBuf>> {
    svg_and_png!(stem, (760, 480), draw_survival(title, series))
}

/// A camera frame taken at a controller switch.
pub struct SwitchFrame {
    /// Step of the switch.
    pub t: usize,
    /// The controller taking over.
    pub to: ControllerId,
    /// The frame (first camera).
    pub image: Image,
}

fn draw_timeline<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    png: bool,
    title: &str,
    controllers: &[ControllerId],
    labels: &[ControllerId],
    frames: &[SwitchFrame],
) -> Res {
    let (w, _) = root.dim_in_pixel();
    let top = root.titled(title, ("sans-serif", 18)).map_err(e)?;
    let (bars, thumbs) = top.split_vertically(140);
    let n = controllers.len().max(1) as f64;
    let x0 = 110i32;
    let width = (w as i32 - x0 - 20).max(10) as f64;
    let xp = |t: usize| x0 + (t as f64 / n * width) as i32;
    for (row, (name, seq)) in [("executed c_t", controllers), ("privileged g(y_t)", labels)].into_iter().enumerate()
    {
        let y = 10 + row as i32 * 50;
        bars.draw(&Text::new(name.to_string(), (4, y + 12), ("sans-serif", 13))).map_err(e)?;
        let mut start = 0;
        for t in 1..=seq.len() {
            if t == seq.len() || seq[t] != seq[start] {
                let c = controller_color(seq[start]);
                bars.draw(&Rectangle::new([(xp(start), y), (xp(t).max(xp(start) + 1), y + 30)], c.filled()))
                    .map_err(e)?;
                start = t;
            }
        }
    }
    for f in frames {
        bars.draw(&PathElement::new(vec![(xp(f.t), 6), (xp(f.t), 96)], BLACK.stroke_width(1))).map_err(e)?;
    }
    bars.draw(&Text::new(format!("t = 0 … {} steps", controllers.len()), (x0, 112), ("sans-serif", 12)))
        .map_err(e)?;
    for (i, name) in ["VLA", "π1", "π2"].iter().enumerate() {
        let x = x0 + 160 + i as i32 * 70;
        let c = controller_color(ControllerId(i as u8));
        bars.draw(&Rectangle::new([(x, 112), (x + 12, 124)], c.filled())).map_err(e)?;
        bars.draw(&Text::new(name.to_string(), (x + 16, 112), ("sans-serif", 12))).map_err(e)?;
    }
    // Frames are blitted in the PNG only: an SVG would need one element per pixel.
    if png {
        let size = 96u32;
        for (i, f) in frames.iter().enumerate() {
            let x = 10 + i as i32 * (size as i32 + 14);
            if x + size as i32 > w as i32 {
                break;
            }
            let img = scale_nearest(&f.image, size);
            if let Some(bm) = BitMapElement::with_owned_buffer((x, 24), (size, size), img) {
                thumbs.draw(&bm).map_err(e)?;
            }
            let c = controller_color(f.to);
            thumbs
                .draw(&Rectangle::new(
                    [(x - 2, 22), (x + size as i32 + 2, 24 + size as i32 + 2)],
                    c.stroke_width(3),
                ))
                .map_err(e)?;
            thumbs.draw(&Text::new(format!("t={} → {}", f.t, f.to), (x, 6), ("sans-serif", 12))).map_err(e)?;
        }
    } else {
        thumbs
            .draw(&Text::new("camera frames at each switch: see the PNG", (10, 10), ("sans-serif", 12)))
            .map_err(e)?;
    }
    Ok(())
}

fn scale_nearest(img: &Image, size: u32) -> Vec<u8> {
    let mut out = vec![0u8; (size * size * 3) as usize];
    if img.width == 0 || img.height == 0 || img.rgb.len() < (img.width * img.height * 3) as usize {
        return out;
    }
    for y in 0..size {
        for x in 0..size {
            let sx = x * img.width / size;
            let sy = y * img.height / size;
            let s = ((sy * img.width + sx) * 3) as usize;
            let d = ((y * size + x) * 3) as usize;
            out[d..d + 3].copy_from_slice(&img.rgb[s..s + 3]);
        }
    }
    out
}

/// The ownership timeline of one episode (executed controller vs privileged label) with frames at switches.
pub fn ownership_timeline(
    stem: &Path,
    title: &str,
    controllers: &[ControllerId],
    labels: &[ControllerId],
    frames: &[SwitchFrame],
) -> anyhow::Result<Vec<PathBuf>> {
    svg_and_png!(stem, (900, 300), draw_timeline(title, controllers, labels, frames))
}

fn draw_curves<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    _png: bool,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> Res {
    let pts = series.iter().flat_map(|s| s.1.iter());
    let (mut x_lo, mut x_hi, mut y_lo, mut y_hi) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(x, y) in pts.filter(|p| p.0.is_finite() && p.1.is_finite()) {
        x_lo = x_lo.min(x);
        x_hi = x_hi.max(x);
        y_lo = y_lo.min(y);
        y_hi = y_hi.max(y);
    }
    if x_lo > x_hi {
        (x_lo, x_hi, y_lo, y_hi) = (0.0, 1.0, 0.0, 1.0);
    }
    let pad = ((y_hi - y_lo) * 0.05).max(1e-6);
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(x_lo..x_hi.max(x_lo + 1e-9), (y_lo - pad)..(y_hi + pad))
        .map_err(e)?;
    chart.configure_mesh().x_desc(x_desc).y_desc(y_desc).draw().map_err(e)?;
    for (i, (name, s)) in series.iter().enumerate() {
        let c = PALETTE[i % PALETTE.len()];
        chart
            .draw_series(LineSeries::new(
                s.iter().copied().filter(|p| p.0.is_finite() && p.1.is_finite()),
                c.stroke_width(2),
            ))
            .map_err(e)?
            .label(name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2)));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw().map_err(e)?;
    Ok(())
}

/// Learning curves (one line per series).
pub fn curves(
    stem: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    series: &[(String, Vec<(f64, f64)>)],
) -> anyhow::Result<Vec<PathBuf>> {
    svg_and_png!(stem, (760, 440), draw_curves(title, x_desc, y_desc, series))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plots_write_svg_and_png() {
        let dir = tempfile::tempdir().unwrap();
        let s = vec![SurvivalSeries {
            label: "vla@10".into(),
            stages: vec![("pickup".into(), 7, 10), ("success".into(), 6, 10)],
        }];
        let files = stage_survival(&dir.path().join("survival"), "stage survival", &s).unwrap();
        let c = [0u8, 0, 1, 1, 0].map(ControllerId);
        let frames = vec![SwitchFrame { t: 2, to: ControllerId(1), image: Image::black("agentview", 8, 8) }];
        let mut more = ownership_timeline(&dir.path().join("timeline"), "episode 0", &c, &c, &frames).unwrap();
        more.extend(
            curves(
                &dir.path().join("curve"),
                "loss",
                "step",
                "loss",
                &[("train".into(), vec![(0.0, 1.0), (1.0, 0.5)])],
            )
            .unwrap(),
        );
        for f in files.iter().chain(&more) {
            assert!(std::fs::metadata(f).unwrap().len() > 100, "{}", f.display());
        }
    }
}
