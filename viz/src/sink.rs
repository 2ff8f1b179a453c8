//! Where a recording goes: an `.rrd` file (the default, no viewer needed), a running viewer over
//! gRPC, or a viewer spawned for it.

use std::path::PathBuf;

/// The recording's destination.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SinkTarget {
    /// Write an `.rrd` file (open it with `rerun FILE`; `pip install rerun-sdk==0.36.3`).
    Record(PathBuf),
    /// Stream to a running viewer, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    Connect(String),
    /// Start a viewer (`rerun` on the PATH) and stream to it.
    Spawn,
}

impl SinkTarget {
    /// `runs/<UTC timestamp>.rrd` under `dir`.
    pub fn default_file(dir: &std::path::Path) -> Self {
        let secs = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs());
        Self::Record(dir.join(format!("{}.rrd", utc_stamp(secs))))
    }
}

/// `YYYYmmdd-HHMMSS` of a Unix time, UTC (civil-from-days, Howard Hinnant's algorithm).
fn utc_stamp(secs: u64) -> String {
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

/// The recording could not be opened or written.
#[derive(Debug, thiserror::Error)]
pub enum VizError {
    /// The file or its directory could not be created.
    #[error("cannot create the recording {path}: {what}")]
    File {
        /// The path.
        path: PathBuf,
        /// Why.
        what: String,
    },
    /// Rerun refused the sink.
    #[error("rerun: {0}")]
    Rerun(String),
    /// A recording could not be read back.
    #[error("cannot read the recording {path}: {what}")]
    Read {
        /// The path.
        path: PathBuf,
        /// Why, and what to do.
        what: String,
    },
}

/// Opens a recording stream named `app_id` on `target`.
pub fn open(app_id: &'static str, target: &SinkTarget) -> Result<rerun::RecordingStream, VizError> {
    let builder = rerun::RecordingStreamBuilder::new(app_id);
    match target {
        SinkTarget::Record(path) => {
            if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                std::fs::create_dir_all(dir).map_err(|e| VizError::File {
                    path: path.clone(),
                    what: e.to_string(),
                })?;
            }
            // Without the footer: its manifest (one entry per chunk written, for random access)
            // is held in memory until the file closes, and a run logs a few hundred chunks a
            // second, so a recording's process grew by ≈ 25 MB a minute (a one-hour run: 1.5
            // GB). The file is still a complete recording, read by the viewer and by `inspect`;
            // `rerun rrd optimize` adds the footer afterwards.
            let file = rerun::sink::FileSink::with_options(
                path,
                rerun::sink::FileSinkOptions {
                    write_footer: false,
                },
            )
            .map_err(|e| VizError::File {
                path: path.clone(),
                what: e.to_string(),
            })?;
            builder.set_sinks((file,)).map_err(|e| VizError::File {
                path: path.clone(),
                what: e.to_string(),
            })
        }
        SinkTarget::Connect(url) => builder
            .connect_grpc_opts(url.clone())
            .map_err(|e| VizError::Rerun(format!("cannot connect to {url}: {e}"))),
        SinkTarget::Spawn => builder.spawn().map_err(|e| {
            VizError::Rerun(format!(
                "cannot spawn a viewer ({e}): install one with `pip install rerun-sdk==0.36.3`"
            ))
        }),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn utc_stamps_are_calendar_dates() {
        assert_eq!(super::utc_stamp(0), "19700101-000000");
        // 2026-12-14 19:52:51 UTC.
        assert_eq!(super::utc_stamp(1_797_277_971), "20261214-195251");
        assert_eq!(super::utc_stamp(951_782_400), "20000229-000000");
    }
}
