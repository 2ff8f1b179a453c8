//! `dlo-servo inspect RUN.rrd …`: the summary and the method's analyses of recorded runs, as a
//! table or JSON, with the PCA of the estimator's features written to a Rerun recording.

use std::path::PathBuf;
use std::process::ExitCode;

use viz::RecordedRun;
use viz::analysis::{self, Settings};

/// Options of `inspect`.
#[derive(Debug, Clone, clap::Args)]
pub struct InspectArgs {
    /// Recordings written by `dlo-servo run` (several: one per material, for the estimator and
    /// clustering analyses).
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// Print the report as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// A condition whose material probabilities moved by at most this counts as still.
    #[arg(long, allow_negative_numbers = true, default_value_t = 0.01, value_parser = crate::cli_numbers::probability)]
    still_below: f64,
    /// Window of the estimator accuracy, s.
    #[arg(long, allow_negative_numbers = true, default_value_t = 2.0, value_parser = crate::cli_numbers::window_seconds)]
    window_s: f64,
    /// Where the PCA projection is written (default: beside the first run, `.pca.rrd`).
    #[arg(long)]
    pca_out: Option<PathBuf>,
    /// Do not write the PCA recording.
    #[arg(long, conflicts_with = "pca_out")]
    no_pca_out: bool,
    /// Where the PNG pictures go: PREFIX.pca.png and PREFIX.boundaries.png (default: beside the
    /// first run, named after it).
    #[arg(long)]
    png_prefix: Option<PathBuf>,
    /// Do not write the PNG pictures.
    #[arg(long, conflicts_with = "png_prefix")]
    no_png: bool,
}

/// Runs `inspect`: 0 on success, 2 when a recording cannot be read.
pub fn run(args: InspectArgs) -> ExitCode {
    let valid = args.window_s.is_finite()
        && args.window_s > 0.0
        && args.still_below.is_finite()
        && args.still_below >= 0.0;
    if !valid {
        eprintln!("error: --window-s must be positive and --still-below non-negative");
        return ExitCode::from(2);
    }
    let mut runs = vec![];
    for p in &args.runs {
        match RecordedRun::read(p) {
            Ok(r) => runs.push(r),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(2);
            }
        }
    }
    let settings = Settings {
        still_below: args.still_below,
        window_s: args.window_s,
        ..Settings::default()
    };
    let report = analysis::analyse(&runs, &settings);
    if args.json {
        match serde_json::to_string_pretty(&report) {
            Ok(j) => println!("{j}"),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(1);
            }
        }
    } else {
        print!("{}", analysis::render(&report));
    }
    if !args.no_pca_out
        && let Some(view) = &report.projection
    {
        let out = args
            .pca_out
            .clone()
            .unwrap_or_else(|| args.runs[0].with_extension("pca.rrd"));
        let written = viz::sink::open("dlo-servo-inspect", &viz::SinkTarget::Record(out.clone()))
            .and_then(|rec| {
                analysis::log_pca(&rec, view)?;
                rec.flush_blocking()
                    .map_err(|e| viz::VizError::Rerun(e.to_string()))
            });
        match written {
            Ok(()) => eprintln!(
                "PCA of {} pooled features written to {} (open with `rerun {}`)",
                view.projection.points.len(),
                out.display(),
                out.display()
            ),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(1);
            }
        }
    }
    if !args.no_png {
        let prefix = args
            .png_prefix
            .clone()
            .unwrap_or_else(|| args.runs[0].with_extension(""));
        let named = |what: &str| {
            let mut p = prefix.clone().into_os_string();
            p.push(format!(".{what}.png"));
            PathBuf::from(p)
        };
        let (pca_png, bounds_png) = (named("pca"), named("boundaries"));
        let written = report
            .projection
            .as_ref()
            .map_or(Ok(()), |view| analysis::write_pca_png(&pca_png, view))
            .and_then(|()| viz::analysis::plots::boundaries_png(&bounds_png, &report.boundaries));
        match written {
            Ok(()) => {
                if let Some(view) = &report.projection {
                    eprintln!(
                        "PCA picture ({} samples; colours in material order red, blue, green, yellow) written to {}",
                        view.projection.points.len(),
                        pca_png.display()
                    );
                }
                eprintln!(
                    "boundary picture (still, within, switched: mean ± s.e.) written to {}",
                    bounds_png.display()
                );
            }
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::from(1);
            }
        }
    }
    ExitCode::SUCCESS
}
