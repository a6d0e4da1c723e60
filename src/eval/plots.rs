//! PNG plots of an evaluation and a run's curves (plotters' bitmap backend). Text uses DejaVu
//! Sans, embedded from `assets/fonts`, so plots need no system fonts.

use std::path::Path;
use std::sync::Once;

use plotters::prelude::*;
use plotters::style::FontStyle;

use super::Evaluation;
use crate::run::EpochMetrics;

const FONT: &str = "alignsim-sans";
static FONT_BYTES: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {message}")]
pub struct PlotError {
    pub path: String,
    pub message: String,
}

fn register_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES)
            .unwrap_or_else(|_| panic!("bug: the embedded font does not parse"));
    });
}

fn error(path: &Path, e: impl std::fmt::Display) -> PlotError {
    PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// White (0) to dark blue (1).
fn heat(v: f64) -> RGBColor {
    let v = v.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64| (a + (b - a) * v) as u8;
    RGBColor(lerp(255.0, 8.0), lerp(255.0, 48.0), lerp(255.0, 107.0))
}

/// Size of one heat-map panel.
const MATRIX_PANEL: (u32, u32) = (1100, 900);

/// Draws a plot into an RGB buffer and writes it as a PNG (the `image` crate's encoder) through
/// a temporary name, renamed when complete: no half-written PNG ever sits under the final name.
fn draw_png(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<(), PlotError>,
) -> Result<(), PlotError> {
    register_font();
    let (width, height) = size;
    let mut pixels = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut pixels, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| error(path, e))?;
        draw(&root)?;
        root.present().map_err(|e| error(path, e))?;
    }
    let image = image::RgbImage::from_raw(width, height, pixels)
        .unwrap_or_else(|| panic!("bug: a {width}x{height} plot buffer of the wrong size"));
    let temporary = path.with_extension("partial.png");
    image
        .save_with_format(&temporary, image::ImageFormat::Png)
        .map_err(|e| error(path, e))?;
    std::fs::rename(&temporary, path).map_err(|e| error(path, e))
}

/// A labelled 8x8 heat map: `cell(t, p)` gives the colour value in [0, 1] and the cell text.
fn matrix_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    names: &[String],
    cell: impl Fn(usize, usize) -> (f64, Vec<String>),
) -> Result<(), PlotError> {
    draw_png(path, MATRIX_PANEL, |root| {
        draw_matrix(root, path, title, x_label, names, cell)
    })
}

/// [`matrix_plot`]'s panel on `root` (coordinates relative to it).
fn draw_matrix(
    root: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    path: &Path,
    title: &str,
    x_label: &str,
    names: &[String],
    cell: impl Fn(usize, usize) -> (f64, Vec<String>),
) -> Result<(), PlotError> {
    let k = names.len();
    {
        let title_font = (FONT, 28).into_font();
        let label_font = (FONT, 18).into_font();
        root.draw(&Text::new(title.to_string(), (40, 20), title_font.clone()))
            .map_err(|e| error(path, e))?;
        let (left, top, size) = (190i32, 90i32, 640i32);
        let step = size / k as i32;
        for (t, name) in names.iter().enumerate() {
            for p in 0..k {
                let (value, lines) = cell(t, p);
                let x0 = left + p as i32 * step;
                let y0 = top + t as i32 * step;
                root.draw(&Rectangle::new(
                    [(x0, y0), (x0 + step, y0 + step)],
                    heat(value).filled(),
                ))
                .map_err(|e| error(path, e))?;
                root.draw(&Rectangle::new(
                    [(x0, y0), (x0 + step, y0 + step)],
                    BLACK.mix(0.2),
                ))
                .map_err(|e| error(path, e))?;
                let color = if value > 0.55 { WHITE } else { BLACK };
                let style = TextStyle::from((FONT, 17).into_font()).color(&color).pos(
                    plotters::style::text_anchor::Pos::new(
                        plotters::style::text_anchor::HPos::Center,
                        plotters::style::text_anchor::VPos::Center,
                    ),
                );
                let line_height = 20;
                let first = y0 + step / 2 - (lines.len() as i32 - 1) * line_height / 2;
                for (i, line) in lines.into_iter().enumerate() {
                    root.draw(&Text::new(
                        line,
                        (x0 + step / 2, first + i as i32 * line_height),
                        style.clone(),
                    ))
                    .map_err(|e| error(path, e))?;
                }
            }
            // Row label (true class), right-aligned left of the grid.
            let style =
                TextStyle::from(label_font.clone()).pos(plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Right,
                    plotters::style::text_anchor::VPos::Center,
                ));
            root.draw(&Text::new(
                name.clone(),
                (left - 10, top + t as i32 * step + step / 2),
                style,
            ))
            .map_err(|e| error(path, e))?;
        }
        // Column labels (predicted class), rotated under the grid.
        for (p, name) in names.iter().enumerate() {
            let style = TextStyle::from(label_font.clone())
                .transform(FontTransform::Rotate270)
                .pos(plotters::style::text_anchor::Pos::new(
                    plotters::style::text_anchor::HPos::Right,
                    plotters::style::text_anchor::VPos::Center,
                ));
            root.draw(&Text::new(
                name.clone(),
                (left + p as i32 * step + step / 2, top + size + 10),
                style,
            ))
            .map_err(|e| error(path, e))?;
        }
        let axis_font = (FONT, 20).into_font();
        root.draw(&Text::new(
            x_label.to_string(),
            (left + size / 2 - 60, top + size + 140),
            axis_font.clone(),
        ))
        .map_err(|e| error(path, e))?;
        root.draw(&Text::new(
            "true class".to_string(),
            (30, top + size / 2 + 50),
            TextStyle::from(axis_font).transform(FontTransform::Rotate270),
        ))
        .map_err(|e| error(path, e))?;
        // Colour scale.
        let (sx, sy, sh) = (left + size + 60, top, size);
        for i in 0..sh {
            let v = 1.0 - f64::from(i) / f64::from(sh);
            root.draw(&Rectangle::new(
                [(sx, sy + i), (sx + 30, sy + i + 1)],
                heat(v).filled(),
            ))
            .map_err(|e| error(path, e))?;
        }
        for (v, label) in [(1.0, "1.0"), (0.5, "0.5"), (0.0, "0.0")] {
            let y = sy + ((1.0 - v) * f64::from(sh)) as i32;
            root.draw(&Text::new(
                label.to_string(),
                (sx + 38, y - 8),
                label_font.clone(),
            ))
            .map_err(|e| error(path, e))?;
        }
    }
    Ok(())
}

/// A confusion-matrix cell: the row-normalised rate, and count and percentage as text.
fn confusion_cell(evaluation: &Evaluation) -> impl Fn(usize, usize) -> (f64, Vec<String>) + '_ {
    let rows: Vec<usize> = evaluation
        .confusion
        .iter()
        .map(|r| r.iter().sum())
        .collect();
    move |t, p| {
        let count = evaluation.confusion[t][p];
        let rate = if rows[t] > 0 {
            count as f64 / rows[t] as f64
        } else {
            0.0
        };
        let lines = match (rows[t], count) {
            (0, _) => vec!["-".to_string()],
            (_, 0) => vec!["0".to_string()],
            _ => vec![count.to_string(), format!("{:.1}%", 100.0 * rate)],
        };
        (rate, lines)
    }
}

/// Confusion matrix: cells coloured by row-normalised rate, showing count and percentage.
pub fn confusion(evaluation: &Evaluation, path: &Path, title: &str) -> Result<(), PlotError> {
    matrix_plot(
        path,
        title,
        "predicted class",
        &evaluation.class_order,
        confusion_cell(evaluation),
    )
}

/// Two confusion matrices side by side (the paper's figure: human left, robot right), each
/// panel with its own title.
pub fn confusion_pair(
    left: (&Evaluation, &str),
    right: (&Evaluation, &str),
    path: &Path,
) -> Result<(), PlotError> {
    let (w, h) = MATRIX_PANEL;
    draw_png(path, (2 * w, h), |root| {
        let (a, b) = root.split_horizontally(w);
        for (area, (evaluation, title)) in [(a, left), (b, right)] {
            draw_matrix(
                &area,
                path,
                title,
                "predicted class",
                &evaluation.class_order,
                confusion_cell(evaluation),
            )?;
        }
        Ok(())
    })
}

/// Mean softmax probability per true class (the paper's heat map).
pub fn mean_probability(
    evaluation: &Evaluation,
    path: &Path,
    title: &str,
) -> Result<(), PlotError> {
    let rows: Vec<usize> = evaluation
        .confusion
        .iter()
        .map(|r| r.iter().sum())
        .collect();
    matrix_plot(
        path,
        title,
        "mean predicted probability of class",
        &evaluation.class_order,
        |t, p| {
            let v = evaluation.mean_probability[t][p];
            (
                v,
                vec![if rows[t] == 0 {
                    "-".into()
                } else {
                    format!("{v:.2}")
                }],
            )
        },
    )
}

/// Train/val loss and accuracy per epoch, two panels.
pub fn curves(history: &[EpochMetrics], path: &Path, title: &str) -> Result<(), PlotError> {
    draw_png(path, (1400, 600), |root| {
        let root = root
            .titled(title, (FONT, 28).into_font())
            .map_err(|e| error(path, e))?;
        let panels = root.split_evenly((1, 2));
        let epochs = history.len().max(1) as f64;
        let series = |m: &EpochMetrics, loss: bool| -> (f64, f64) {
            if loss {
                (m.train_loss, m.val_loss)
            } else {
                (m.train_accuracy, m.val_accuracy)
            }
        };
        // A joint run's objective (CE_h + CE_r - lambda S_soft) can go below zero.
        let joint = history.iter().any(|m| m.val_alignment_soft.is_some());
        let min_loss = history
            .iter()
            .flat_map(|m| [m.train_loss, m.val_loss])
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::min)
            * 1.1;
        for (panel, loss) in panels.iter().zip([true, false]) {
            let min_y = if loss { min_loss } else { 0.0 };
            let max_y = if loss {
                history
                    .iter()
                    .flat_map(|m| [m.train_loss, m.val_loss])
                    .filter(|v| v.is_finite())
                    .fold(0.0f64, f64::max)
                    * 1.1
            } else {
                1.0
            };
            let mut chart = ChartBuilder::on(panel)
                .caption(
                    if loss && joint {
                        "objective: CE human + CE robot - lambda S_soft"
                    } else if loss {
                        "loss (weighted cross-entropy)"
                    } else if joint {
                        "frame accuracy (mean of the two branches)"
                    } else {
                        "frame accuracy"
                    },
                    (FONT, 22).into_font(),
                )
                .margin(20)
                .x_label_area_size(50)
                .y_label_area_size(70)
                .build_cartesian_2d(0.5f64..epochs + 0.5, min_y..max_y.max(min_y + 1e-6))
                .map_err(|e| error(path, e))?;
            chart
                .configure_mesh()
                .x_label_formatter(&|x| {
                    // Whole epochs only ("10", not "10.0"; no labels between epochs).
                    if (x - x.round()).abs() < 1e-6 {
                        format!("{}", x.round() as i64)
                    } else {
                        String::new()
                    }
                })
                .x_desc("epoch")
                .y_desc(if loss { "loss" } else { "accuracy" })
                .label_style((FONT, 16).into_font())
                .axis_desc_style((FONT, 18).into_font())
                .draw()
                .map_err(|e| error(path, e))?;
            for (is_val, color, name) in [(false, BLUE, "train"), (true, RED, "val")] {
                let points: Vec<(f64, f64)> = history
                    .iter()
                    .map(|m| {
                        let (tr, va) = series(m, loss);
                        (m.epoch as f64, if is_val { va } else { tr })
                    })
                    .collect();
                chart
                    .draw_series(LineSeries::new(points.clone(), color.stroke_width(3)))
                    .map_err(|e| error(path, e))?
                    .label(name)
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
                    });
                chart
                    .draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled())))
                    .map_err(|e| error(path, e))?;
            }
            chart
                .configure_series_labels()
                .label_font((FONT, 18).into_font())
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| error(path, e))?;
        }
        Ok(())
    })
}

/// Per-class accuracy as grouped bars: one group per class (canonical order), one bar per
/// series (name, accuracy per class; NaN for a class without frames, drawn as no bar).
pub fn class_bars(
    series: &[(String, [f64; crate::vocab::phase::Phase::COUNT])],
    path: &Path,
    title: &str,
) -> Result<(), PlotError> {
    use crate::vocab::phase::Phase;
    // Pairs of dark and light shades: series 2k and 2k + 1 are a variant and its reference.
    let colors = [
        RGBColor(31, 119, 180),
        RGBColor(158, 190, 224),
        RGBColor(44, 160, 44),
        RGBColor(152, 223, 138),
        RGBColor(214, 39, 40),
        RGBColor(255, 152, 150),
    ];
    draw_png(path, (1400, 650), |root| {
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FONT, 26).into_font())
            .margin(20)
            .x_label_area_size(60)
            .y_label_area_size(70)
            // Headroom above 1 for the legend, so it never covers a bar; the axis, its ticks
            // and the grid span only where an accuracy can be: 0 to 1 in tenths.
            .build_cartesian_2d(
                0.0f64..Phase::COUNT as f64,
                (0.0f64..1.3)
                    .with_key_points((0..=10).map(|k| f64::from(k) / 10.0).collect())
                    .with_light_points((0..=20).map(|k| f64::from(k) / 20.0))
                    .partial_axis(0.0..1.0),
            )
            .map_err(|e| error(path, e))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(Phase::COUNT * 2 + 1)
            .x_label_formatter(&|x| {
                let k = (x - 0.5).round();
                if (x - 0.5 - k).abs() < 1e-6 && (0.0..Phase::COUNT as f64).contains(&k) {
                    Phase::ALL[k as usize].name().to_string()
                } else {
                    String::new()
                }
            })
            .y_label_formatter(&|y| format!("{y:.1}"))
            .x_desc("phase (a 0 marks an accuracy of zero; no bar: no frames of that class)")
            .y_desc("accuracy")
            .label_style((FONT, 16).into_font())
            .axis_desc_style((FONT, 18).into_font())
            .draw()
            .map_err(|e| error(path, e))?;
        let n = series.len().max(1) as f64;
        let width = 0.8 / n;
        for (s, (name, values)) in series.iter().enumerate() {
            let color = colors[s % colors.len()];
            let bars = values
                .iter()
                .enumerate()
                .filter(|(_, v)| v.is_finite())
                .map(move |(c, &v)| {
                    let x0 = c as f64 + 0.1 + s as f64 * width;
                    Rectangle::new([(x0, 0.0), (x0 + width * 0.92, v)], color.filled())
                });
            chart
                .draw_series(bars)
                .map_err(|e| error(path, e))?
                .label(name.clone())
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 6), (x + 16, y + 6)], color.filled())
                });
            let zeros = values
                .iter()
                .enumerate()
                .filter(|(_, v)| **v == 0.0)
                .map(move |(c, _)| {
                    let x = c as f64 + 0.1 + (s as f64 + 0.3) * width;
                    Text::new("0", (x, 0.04), (FONT, 15).into_font().color(&color))
                });
            chart.draw_series(zeros).map_err(|e| error(path, e))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .label_font((FONT, 16).into_font())
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(|e| error(path, e))?;
        Ok(())
    })
}

/// One colour per phase (canonical order), shared by every per-class line and band.
pub const PHASE_COLORS: [RGBColor; crate::vocab::phase::Phase::COUNT] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(44, 160, 44),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// One pair's alignment trace: per class, P_H and P_R over the common timeline (two panels),
/// and under them bands of the true human and robot phases and of where the two argmax
/// classes agree. `steps[t]` = (P_H, P_R, true human phase, true robot phase) at step t.
pub fn alignment_trace(
    steps: &[(
        [f32; crate::vocab::phase::Phase::COUNT],
        [f32; crate::vocab::phase::Phase::COUNT],
        crate::vocab::phase::Phase,
        crate::vocab::phase::Phase,
    )],
    path: &Path,
    title: &str,
) -> Result<(), PlotError> {
    use crate::vocab::phase::Phase;
    let n = steps.len().max(1) as f64;
    draw_png(path, (1500, 1000), |root| {
        let root = root
            .titled(title, (FONT, 26).into_font())
            .map_err(|e| error(path, e))?;
        let (charts, legend) = root.split_horizontally(1290);
        let (panels, bands) = charts.split_vertically(700);
        let panels = panels.split_evenly((2, 1));
        for (panel, (branch, pick)) in panels.iter().zip([("human", 0usize), ("robot", 1)]) {
            let mut chart = ChartBuilder::on(panel)
                .caption(
                    format!("{branch} branch: P(class) at each timeline step"),
                    (FONT, 20).into_font(),
                )
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(190)
                .build_cartesian_2d(0.0f64..n, 0.0f64..1.05)
                .map_err(|e| error(path, e))?;
            chart
                .configure_mesh()
                .x_desc("common timeline step")
                .x_label_formatter(&|x| format!("{}", x.round() as i64))
                .y_desc("probability")
                .y_labels(6)
                .label_style((FONT, 15).into_font())
                .axis_desc_style((FONT, 17).into_font())
                .draw()
                .map_err(|e| error(path, e))?;
            for (c, color) in PHASE_COLORS.iter().enumerate() {
                let points = steps.iter().enumerate().map(|(t, s)| {
                    let p = if pick == 0 { s.0[c] } else { s.1[c] };
                    (t as f64 + 0.5, f64::from(p))
                });
                chart
                    .draw_series(LineSeries::new(points, color.stroke_width(2)))
                    .map_err(|e| error(path, e))?;
            }
        }
        // Bands: rows 2 (human truth), 1 (robot truth), 0 (argmax agreement).
        let rows = ["argmax agree", "robot: true phase", "human: true phase"];
        let mut chart = ChartBuilder::on(&bands)
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(190)
            .build_cartesian_2d(0.0f64..n, 0.0f64..3.0)
            .map_err(|e| error(path, e))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("common timeline step")
            .x_label_formatter(&|x| format!("{}", x.round() as i64))
            .y_labels(7)
            .y_label_formatter(&|y| {
                let k = (y - 0.5).round();
                if (y - 0.5 - k).abs() < 1e-6 && (0.0..3.0).contains(&k) {
                    rows[k as usize].to_string()
                } else {
                    String::new()
                }
            })
            .label_style((FONT, 15).into_font())
            .axis_desc_style((FONT, 17).into_font())
            .draw()
            .map_err(|e| error(path, e))?;
        let argmax = |p: &[f32; Phase::COUNT]| super::metrics::argmax(p);
        let cells = steps.iter().enumerate().flat_map(|(t, s)| {
            let x0 = t as f64;
            let agree = argmax(&s.0) == argmax(&s.1);
            [
                (2.0, PHASE_COLORS[s.2.index()]),
                (1.0, PHASE_COLORS[s.3.index()]),
                (
                    0.0,
                    if agree {
                        RGBColor(40, 40, 40)
                    } else {
                        RGBColor(235, 235, 235)
                    },
                ),
            ]
            .map(|(y, color)| Rectangle::new([(x0, y + 0.1), (x0 + 1.0, y + 0.9)], color.filled()))
        });
        chart.draw_series(cells).map_err(|e| error(path, e))?;
        // Legend: the class colours, and what the agreement band's colours mean.
        let font = (FONT, 18).into_font();
        legend
            .draw(&Text::new("class", (10, 60), font.clone()))
            .map_err(|e| error(path, e))?;
        for (k, phase) in Phase::ALL.iter().enumerate() {
            let y = 95 + 34 * k as i32;
            legend
                .draw(&Rectangle::new(
                    [(10, y), (40, y + 18)],
                    PHASE_COLORS[k].filled(),
                ))
                .map_err(|e| error(path, e))?;
            legend
                .draw(&Text::new(phase.name(), (50, y), font.clone()))
                .map_err(|e| error(path, e))?;
        }
        for (k, (color, text)) in [
            (RGBColor(40, 40, 40), "argmax equal"),
            (RGBColor(235, 235, 235), "argmax differ"),
        ]
        .into_iter()
        .enumerate()
        {
            let y = 420 + 34 * k as i32;
            legend
                .draw(&Rectangle::new([(10, y), (40, y + 18)], color.filled()))
                .map_err(|e| error(path, e))?;
            legend
                .draw(&Rectangle::new([(10, y), (40, y + 18)], BLACK.mix(0.4)))
                .map_err(|e| error(path, e))?;
            legend
                .draw(&Text::new(text, (50, y), font.clone()))
                .map_err(|e| error(path, e))?;
        }
        Ok(())
    })
}
