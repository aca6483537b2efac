//! The figures, drawn with plotters and an embedded DejaVu font (no system fonts needed):
//! Fig. 3, the reward of every (episode, step) as a heatmap; Fig. 4, an evaluation episode's
//! femur and tibia torques with the torso height; learning curves with a band across seeds.

use crate::analysis::{Episode, LOCK_TORQUE_FRACTION};
use plotters::chart::DualCoordChartContext;
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::element::BitMapElement;
use plotters::prelude::*;
use plotters::style::colors::colormaps::ViridisRGB;
use std::path::Path;
use std::sync::Once;
use thiserror::Error;

#[derive(Debug, Error)]
#[error("drawing {path}: {message}")]
pub struct PlotError {
    path: String,
    message: String,
}

impl PlotError {
    pub(crate) fn new(path: &Path, message: String) -> PlotError {
        PlotError {
            path: path.display().to_string(),
            message,
        }
    }
}

/// What went wrong while drawing a figure: plotters' error, as text (its type is the
/// backend's).
#[derive(Debug, Error)]
#[error("{0}")]
pub struct DrawError(pub String);

impl From<String> for DrawError {
    fn from(message: String) -> DrawError {
        DrawError(message)
    }
}

/// A drawing's result.
pub(crate) type Drawn = Result<(), DrawError>;

pub(crate) fn register_font() {
    static FONT: Once = Once::new();
    FONT.call_once(|| {
        // The bytes are DejaVu Sans, a valid TrueType font.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

pub(crate) const FONT: &str = "sans-serif";

/// The heatmap's cells: one per (episode, step), episode-major; NaN where an episode ended
/// early.
#[derive(Clone, Debug, PartialEq)]
pub struct Cells {
    pub episodes: usize,
    pub steps: usize,
    pub values: Vec<f64>,
}

impl Cells {
    pub fn new(rewards: &[Vec<f64>]) -> Cells {
        let steps = rewards.iter().map(Vec::len).max().unwrap_or(0);
        let mut values = vec![f64::NAN; rewards.len() * steps];
        for (e, row) in rewards.iter().enumerate() {
            values[e * steps..e * steps + row.len()].copy_from_slice(row);
        }
        Cells {
            episodes: rewards.len(),
            steps,
            values,
        }
    }

    /// The reward of `episode` (0-based) at `step` (1-based, as logged).
    pub fn get(&self, episode: usize, step: usize) -> f64 {
        self.values[episode * self.steps + step - 1]
    }

    /// The colour of each cell, as an RGB image of `episodes` × `steps` pixels with episode
    /// on x and the first step at the bottom.
    pub fn image(&self, range: (f64, f64)) -> Vec<u8> {
        let mut buf = vec![255u8; self.episodes * self.steps * 3];
        for e in 0..self.episodes {
            for s in 0..self.steps {
                let (x, y) = (e, self.steps - 1 - s);
                let i = 3 * (y * self.episodes + x);
                buf[i..i + 3].copy_from_slice(&colour(self.values[e * self.steps + s], range));
            }
        }
        buf
    }
}

/// Viridis colour of `v` within `range`; white for a missing cell.
pub fn colour(v: f64, (lo, hi): (f64, f64)) -> [u8; 3] {
    if v.is_nan() {
        return [255, 255, 255];
    }
    let c = ViridisRGB::get_color_normalized(v.clamp(lo, hi), lo, hi);
    [c.0, c.1, c.2]
}

/// `image` (w × h RGB) scaled to `width` × `height` by nearest neighbour.
fn scale(image: &[u8], (w, h): (usize, usize), (width, height): (usize, usize)) -> Vec<u8> {
    let mut out = vec![255u8; width * height * 3];
    for py in 0..height {
        let y = py * h / height.max(1);
        for px in 0..width {
            let x = px * w / width.max(1);
            let (o, i) = (3 * (py * width + px), 3 * (y * w + x));
            out[o..o + 3].copy_from_slice(&image[i..i + 3]);
        }
    }
    out
}

/// The error of drawing into `path`.
pub(crate) fn plot_error(path: &Path) -> impl Fn(DrawError) -> PlotError + '_ {
    error(path)
}

fn error(path: &Path) -> impl Fn(DrawError) -> PlotError + '_ {
    move |e| PlotError {
        path: path.display().to_string(),
        message: e.0,
    }
}

/// Fig. 3: the reward over episodes (x) and steps (y), colour = reward, with a colour bar.
pub fn heatmap(
    cells: &Cells,
    range: (f64, f64),
    title: &str,
    png: &Path,
    svg: Option<&Path>,
) -> Result<(), PlotError> {
    register_font();
    let size = (1000, 520);
    draw_heatmap(
        &BitMapBackend::new(png, size).into_drawing_area(),
        cells,
        range,
        title,
    )
    .map_err(error(png))?;
    if let Some(svg) = svg {
        draw_heatmap(
            &SVGBackend::new(svg, size).into_drawing_area(),
            cells,
            range,
            title,
        )
        .map_err(error(svg))?;
    }
    Ok(())
}

fn draw_heatmap<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    cells: &Cells,
    range: (f64, f64),
    title: &str,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let (left, right) = root.split_horizontally(880);
    let (episodes, steps) = (cells.episodes.max(1) as f64, cells.steps.max(1) as f64);
    let mut chart = ChartBuilder::on(&left)
        .caption(title, (FONT, 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..episodes, 0.0..steps)
        .map_err(e)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_desc("episode")
        .y_desc("timestep")
        .label_style((FONT, 14))
        .draw()
        .map_err(e)?;
    let (w, h) = chart.plotting_area().dim_in_pixel();
    let image = scale(
        &cells.image(range),
        (cells.episodes, cells.steps),
        (w as usize, h as usize),
    );
    if let Some(element) = BitMapElement::with_owned_buffer((0.0, steps), (w, h), image) {
        chart.draw_series(std::iter::once(element)).map_err(e)?;
    }
    // The colour bar.
    let mut bar = ChartBuilder::on(&right)
        .margin_top(45)
        .margin_bottom(52)
        .margin_right(10)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..1.0, range.0..range.1)
        .map_err(e)?;
    bar.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_desc("reward")
        .label_style((FONT, 14))
        .draw()
        .map_err(e)?;
    let levels = 100;
    let span = (range.1 - range.0) / levels as f64;
    bar.draw_series((0..levels).map(|i| {
        let lo = range.0 + i as f64 * span;
        let [r, g, b] = colour(lo + span / 2.0, range);
        Rectangle::new([(0.0, lo), (1.0, lo + span)], RGBColor(r, g, b).filled())
    }))
    .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// Fig. 4: one leg's femur and tibia torques (left axis) and the torso height with the goal
/// (right axis) over an evaluation episode; `locks` are noted in the caption.
pub fn torques_and_height(
    episode: &Episode,
    leg: &str,
    stall: f64,
    goal_height: f64,
    locks: &str,
    title: &str,
    png: &Path,
) -> Result<(), PlotError> {
    register_font();
    let root = BitMapBackend::new(png, (1000, 520)).into_drawing_area();
    draw_torques(&root, episode, leg, stall, goal_height, locks, title).map_err(error(png))
}

fn draw_torques<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    episode: &Episode,
    leg: &str,
    stall: f64,
    goal_height: f64,
    locks: &str,
    title: &str,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let end = episode.time.last().copied().unwrap_or(1.0).max(1e-3);
    let top = episode
        .torso_height
        .iter()
        .copied()
        .fold(goal_height, f64::max)
        * 1.2;
    let mut chart = ChartBuilder::on(root)
        .caption(format!("{title}  (DoF lock: {locks})"), (FONT, 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .right_y_label_area_size(60)
        .build_cartesian_2d(0.0..end, -1.15 * stall..1.15 * stall)
        .map_err(e)?
        .set_secondary_coord(0.0..end, 0.0..top);
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("torque (N·m)")
        .label_style((FONT, 14))
        .draw()
        .map_err(e)?;
    chart
        .configure_secondary_axes()
        .y_desc("torso height (m)")
        .label_style((FONT, 14))
        .draw()
        .map_err(e)?;
    draw_leg_torques(&mut chart, episode, leg, stall, end)?;
    draw_height(&mut chart, episode, goal_height, end)?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

type Xy = Cartesian2d<RangedCoordf64, RangedCoordf64>;

/// Torso height and the goal on the secondary axis of Fig. 4.
/// The femur and tibia torques of `leg`, and the saturation lines at ± the lock fraction of
/// `stall`.
fn draw_leg_torques<DB: DrawingBackend>(
    chart: &mut DualCoordChartContext<'_, DB, Xy, Xy>,
    episode: &Episode,
    leg: &str,
    stall: f64,
    end: f64,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    // Where a torque counts as saturated.
    let limit = LOCK_TORQUE_FRACTION * stall;
    for y in [limit, -limit] {
        chart
            .draw_series(LineSeries::new(
                [(0.0, y), (end, y)],
                RGBColor(180, 180, 180).stroke_width(1),
            ))
            .map_err(e)?;
    }
    let colours = [RGBColor(31, 119, 180), RGBColor(214, 39, 40)];
    for (kind, colour) in ["femur", "tibia"].into_iter().zip(colours) {
        let joint = format!("{leg}_{kind}");
        let Some(torque) = episode.torque(&joint) else {
            continue;
        };
        chart
            .draw_series(LineSeries::new(
                episode.time.iter().copied().zip(torque.iter().copied()),
                colour.stroke_width(2),
            ))
            .map_err(e)?
            .label(format!("{joint} torque"))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
    }
    Ok(())
}

fn draw_height<DB: DrawingBackend>(
    chart: &mut DualCoordChartContext<'_, DB, Xy, Xy>,
    episode: &Episode,
    goal_height: f64,
    end: f64,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let green = RGBColor(44, 160, 44);
    let height = episode
        .time
        .iter()
        .copied()
        .zip(episode.torso_height.iter().copied());
    chart
        .draw_secondary_series(LineSeries::new(height, BLACK.stroke_width(2)))
        .map_err(e)?
        .label("torso height")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(2)));
    chart
        .draw_secondary_series(LineSeries::new(
            [(0.0, goal_height), (end, goal_height)],
            green.stroke_width(1),
        ))
        .map_err(e)?
        .label("goal height")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], green.stroke_width(1)));
    Ok(())
}

/// The legend box of a one-axis chart.
/// The legend of a chart's labelled series, boxed, at `position`.
pub(crate) fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> Drawn {
    chart
        .configure_series_labels()
        .position(position)
        .label_font((FONT, 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| DrawError(e.to_string()))
}

/// Mean and SD ([`crate::stats`]) across seeds of per-episode returns, smoothed by a moving average of `window`
/// episodes, over the episodes every seed has.
pub fn band(seeds: &[Vec<f64>], window: usize) -> Vec<(f64, f64)> {
    let n = seeds.iter().map(Vec::len).min().unwrap_or(0);
    let smoothed: Vec<Vec<f64>> = (seeds.iter())
        .map(|s| crate::stats::moving_average(&s[..n], window))
        .collect();
    (0..n)
        .map(|i| {
            let at: Vec<f64> = smoothed.iter().map(|s| s[i]).collect();
            crate::stats::mean_sd(&at)
        })
        .collect()
}

/// Learning curves: per label, the mean return per episode across its seeds with a ±1 SD band.
pub fn learning_curves(
    curves: &[(String, Vec<Vec<f64>>)],
    window: usize,
    title: &str,
    png: &Path,
) -> Result<(), PlotError> {
    register_font();
    let root = BitMapBackend::new(png, (1000, 520)).into_drawing_area();
    draw_curves(&root, curves, window, title).map_err(error(png))
}

fn draw_curves<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    curves: &[(String, Vec<Vec<f64>>)],
    window: usize,
    title: &str,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    // Label, number of seeds, (mean, SD) per episode.
    type Band = (String, usize, Vec<(f64, f64)>);
    let bands: Vec<Band> = curves
        .iter()
        .map(|(label, seeds)| (label.clone(), seeds.len(), band(seeds, window)))
        .collect();
    let episodes = bands.iter().map(|b| b.2.len()).max().unwrap_or(1).max(2);
    let (lo, hi) = bands
        .iter()
        .flat_map(|b| b.2.iter().flat_map(|(m, s)| [m - s, m + s]))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (-1.0, 1.0)
    };
    let pad = 0.05 * (hi - lo);
    let mut chart = ChartBuilder::on(root)
        .caption(title, (FONT, 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(1.0..episodes as f64, lo - pad..hi + pad)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("episode")
        .y_desc(format!("return (moving average of {window})"))
        .label_style((FONT, 14))
        .draw()
        .map_err(e)?;
    for (i, (label, seeds, points)) in bands.iter().enumerate() {
        let colour = Palette99::pick(i).to_rgba();
        draw_band(
            &mut chart,
            points,
            colour,
            &format!("{label} ({seeds} seeds)"),
        )?;
    }
    draw_legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    root.present().map_err(e)?;
    Ok(())
}

/// A mean curve per episode with its ± 1 SD band, labelled `label`.
fn draw_band<DB: DrawingBackend>(
    chart: &mut ChartContext<'_, DB, Xy>,
    points: &[(f64, f64)],
    colour: RGBAColor,
    label: &str,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let upper = points
        .iter()
        .enumerate()
        .map(|(k, (m, s))| ((k + 1) as f64, m + s));
    let lower = points
        .iter()
        .enumerate()
        .rev()
        .map(|(k, (m, s))| ((k + 1) as f64, m - s));
    chart
        .draw_series(std::iter::once(Polygon::new(
            upper.chain(lower).collect::<Vec<_>>(),
            colour.mix(0.2).filled(),
        )))
        .map_err(e)?;
    chart
        .draw_series(LineSeries::new(
            points
                .iter()
                .enumerate()
                .map(|(k, (m, _))| ((k + 1) as f64, *m)),
            colour.stroke_width(2),
        ))
        .map_err(e)?
        .label(label)
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
    Ok(())
}

/// One learner's diagnostics: (update, value) points per quantity, from `learning-<g>.csv`.
pub struct LearningSeries {
    pub label: String,
    pub critic_loss: Vec<(f64, f64)>,
    pub mean_q: Vec<(f64, f64)>,
}

/// The learners' critic loss and mean Q over the updates, one line per learner, in two panels.
pub fn learning_diagnostics(
    series: &[LearningSeries],
    title: &str,
    png: &Path,
) -> Result<(), PlotError> {
    register_font();
    let root = BitMapBackend::new(png, (1000, 700)).into_drawing_area();
    let draw = || -> Drawn {
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let (top, bottom) = root.split_vertically(350);
        let loss: Vec<_> = series.iter().map(|s| (&s.label, &s.critic_loss)).collect();
        let q: Vec<_> = series.iter().map(|s| (&s.label, &s.mean_q)).collect();
        line_panel(&top, title, "critic loss", &loss)?;
        line_panel(&bottom, "", "mean Q(s, μ(s))", &q)?;
        root.present().map_err(|e| DrawError(e.to_string()))
    };
    draw().map_err(error(png))
}

fn line_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    y_desc: &str,
    lines: &[(&String, &Vec<(f64, f64)>)],
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let points = || lines.iter().flat_map(|(_, p)| p.iter());
    let x_max = points().map(|p| p.0).fold(1.0, f64::max);
    let (lo, hi) = points().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
        (lo.min(p.1), hi.max(p.1))
    });
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (-1.0, 1.0)
    };
    let pad = 0.05 * (hi - lo);
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT, 20))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..x_max, lo - pad..hi + pad)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("update")
        .y_desc(y_desc)
        .label_style((FONT, 14))
        .draw()
        .map_err(e)?;
    for (i, (label, points)) in lines.iter().enumerate() {
        let colour = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(
                points.iter().copied(),
                colour.stroke_width(2),
            ))
            .map_err(e)?
            .label(label.as_str())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_heatmap_has_a_cell_per_episode_and_step_coloured_by_its_reward() {
        let rewards = vec![vec![-1.0, 0.0, 0.5], vec![0.2, 0.3]];
        let cells = Cells::new(&rewards);
        assert_eq!((cells.episodes, cells.steps), (2, 3));
        assert_eq!(cells.get(0, 3), 0.5);
        assert_eq!(cells.get(1, 1), 0.2);
        assert!(cells.get(1, 3).is_nan(), "episode 1 ended after two steps");
        let range = (-1.0, 0.5);
        let image = cells.image(range);
        let pixel = |e: usize, s: usize| {
            let y = cells.steps - s; // step s (1-based) from the bottom
            let i = 3 * (y * cells.episodes + e);
            [image[i], image[i + 1], image[i + 2]]
        };
        assert_eq!(pixel(0, 1), colour(-1.0, range));
        assert_eq!(pixel(0, 3), colour(0.5, range));
        assert_eq!(pixel(1, 2), colour(0.3, range));
        assert_ne!(colour(-1.0, range), colour(0.5, range));
        assert_eq!(pixel(1, 3), [255, 255, 255]);
    }

    #[test]
    fn figures_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let cells = Cells::new(&[vec![-1.0, 0.0], vec![0.5, 0.4]]);
        let png = dir.path().join("h.png");
        let svg = dir.path().join("h.svg");
        heatmap(&cells, (-1.0, 0.5), "heat", &png, Some(&svg)).unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);
        assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
        let curves = dir.path().join("c.png");
        learning_curves(
            &[("a".into(), vec![vec![1.0, 2.0, 3.0], vec![1.0, 3.0, 5.0]])],
            2,
            "curves",
            &curves,
        )
        .unwrap();
        assert!(curves.is_file());
        assert_eq!(
            band(&[vec![1.0, 3.0], vec![3.0, 5.0]], 1),
            [(2.0, 2f64.sqrt()), (4.0, 2f64.sqrt())]
        );
    }
}
