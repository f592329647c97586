//! The training curve: success rate (last 100 episodes) versus training frames, one line
//! per `train.csv` — the paper's Figure 3.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _, Result};
use plotters::prelude::*;

/// One curve read from a `train.csv`.
pub struct Curve {
    pub label: String,
    /// (frames, success rate)
    pub points: Vec<(f64, f64)>,
}

/// Reads one curve. `spec` is a `train.csv`, or several joined by commas: the consecutive
/// stages of one policy (a run, then runs started from it with a recipe's `init_from`),
/// drawn as one line with each stage's frames after the previous stage's last, labelled
/// `first + second + ...`.
pub fn read_curve(spec: &Path) -> Result<Curve> {
    let text = spec.to_string_lossy();
    let mut curve = Curve {
        label: String::new(),
        points: Vec::new(),
    };
    let mut offset = 0.0;
    for (i, stage) in text.split(',').enumerate() {
        let c = read_stage(Path::new(stage))?;
        let last = c.points.last().map_or(0.0, |p| p.0);
        curve
            .points
            .extend(c.points.iter().map(|&(f, r)| (f + offset, r)));
        offset += last;
        if i > 0 {
            curve.label.push_str(" + ");
        }
        curve.label.push_str(&c.label);
    }
    Ok(curve)
}

fn read_stage(csv: &Path) -> Result<Curve> {
    let text =
        std::fs::read_to_string(csv).with_context(|| format!("reading {}", csv.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let col = |name: &str| {
        header
            .iter()
            .position(|h| *h == name)
            .with_context(|| format!("{}: no column {name:?}", csv.display()))
    };
    let (fi, si) = (col("frames")?, col("success_rate")?);
    let mut points = Vec::new();
    for (n, l) in lines.enumerate() {
        let f: Vec<&str> = l.split(',').collect();
        let parse = |i: usize| -> Result<f64> {
            f.get(i)
                .and_then(|v| v.parse().ok())
                .with_context(|| format!("{}: line {}: bad value", csv.display(), n + 2))
        };
        points.push((parse(fi)?, parse(si)?));
    }
    let label = csv
        .parent()
        .and_then(|p| p.file_name())
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| csv.display().to_string());
    Ok(Curve { label, points })
}

/// Plots the curves of `csvs` into the PNG `out`.
pub fn plot_success(csvs: &[PathBuf], out: &Path) -> Result<()> {
    if csvs.is_empty() {
        bail!("no train.csv given");
    }
    let curves: Vec<Curve> = csvs.iter().map(|p| read_curve(p)).collect::<Result<_>>()?;
    // Fonts are embedded (DejaVu Sans) so plotting works on a machine without fonts.
    let _ = plotters::style::register_font(
        "sans-serif",
        plotters::style::FontStyle::Normal,
        dejavu::sans::regular(),
    );
    let max_f = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let root = BitMapBackend::new(out, (900, 560)).into_drawing_area();
    let err = |e: String| anyhow::anyhow!("plotting {}: {e}", out.display());
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let mut chart = ChartBuilder::on(&root)
        .caption("Success rate vs training frames", ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..max_f, 0.0..1.0)
        .map_err(|e| err(e.to_string()))?;
    chart
        .configure_mesh()
        .x_desc("training frames")
        .y_desc("success rate (last 100 episodes)")
        .x_label_formatter(&|v| format!("{:.0}k", v / 1e3))
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(|e| err(e.to_string()))?;
    let colours = [RED, BLUE, GREEN, MAGENTA, CYAN, BLACK];
    for (i, c) in curves.iter().enumerate() {
        let col = colours[i % colours.len()];
        chart
            .draw_series(LineSeries::new(
                c.points.iter().copied(),
                col.stroke_width(2),
            ))
            .map_err(|e| err(e.to_string()))?
            .label(c.label.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], col.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::UpperLeft)
        .draw()
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn comma_joined_stages_continue_the_frame_count() {
        let dir = std::env::temp_dir().join(format!("kprl-plot-{}", std::process::id()));
        let (a, b) = (dir.join("first"), dir.join("second"));
        std::fs::create_dir_all(&a).unwrap();
        std::fs::create_dir_all(&b).unwrap();
        let header = "update,frames,success_rate";
        std::fs::write(
            a.join("train.csv"),
            format!("{header}\n1,100,0.1\n2,200,0.2\n"),
        )
        .unwrap();
        std::fs::write(
            b.join("train.csv"),
            format!("{header}\n1,50,0.3\n2,100,0.4\n"),
        )
        .unwrap();
        let spec = format!(
            "{},{}",
            a.join("train.csv").display(),
            b.join("train.csv").display()
        );
        let c = read_curve(Path::new(&spec)).unwrap();
        assert_eq!(c.label, "first + second");
        assert_eq!(
            c.points,
            vec![(100.0, 0.1), (200.0, 0.2), (250.0, 0.3), (300.0, 0.4)]
        );
        let single = read_curve(&b.join("train.csv")).unwrap();
        assert_eq!(
            (single.label.as_str(), single.points[0]),
            ("second", (50.0, 0.3))
        );
        let missing = format!("{spec},{}", dir.join("nope/train.csv").display());
        let err = read_curve(Path::new(&missing)).err().unwrap().to_string();
        assert!(err.contains("nope"), "{err}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
