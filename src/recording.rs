//! The run's Rerun recording: where it goes (`--record`, `--connect`, `--spawn`; by default
//! `runs/<UTC time>.rrd`), and the conversion of the worker's reports into viz records. A failing
//! sink is reported once and counted; it never stops the run.

use std::path::PathBuf;

use ml_worker::worker::WorkerReport;
use rt_core::telemetry::{ServoEvent, TickTelemetry};
use viz::record::Frame;
use viz::{ChunkRecord, ObservationRecord, RolloutLogger, SinkTarget, WorkerRecord};

/// Recording options of `run`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RecordArgs {
    /// Write the recording to this `.rrd` file (default: runs/<UTC time>.rrd).
    #[arg(long)]
    pub record: Option<PathBuf>,
    /// Stream to a running Rerun viewer instead, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, conflicts_with = "record")]
    pub connect: Option<String>,
    /// Start a Rerun viewer and stream to it (`pip install rerun-sdk==0.36.3`).
    #[arg(long, conflicts_with_all = ["record", "connect"])]
    pub spawn: bool,
    /// Do not record.
    #[arg(long, conflicts_with_all = ["record", "connect", "spawn"])]
    pub no_record: bool,
}

/// An open recording.
pub struct Recording {
    logger: RolloutLogger,
    target: SinkTarget,
    errors: u64,
}

impl Recording {
    /// Opens the recording `args` ask for (None with `--no-record`).
    /// `ground_truth` is the material actually used, when known (for the analyses).
    pub fn open(
        args: &RecordArgs,
        config: &dlo_config::Config,
        ground_truth: Option<dlo_config::Material>,
    ) -> Result<Option<Self>, String> {
        if args.no_record {
            return Ok(None);
        }
        let target = if let Some(p) = &args.record {
            SinkTarget::Record(p.clone())
        } else if let Some(url) = &args.connect {
            SinkTarget::Connect(url.clone())
        } else if args.spawn {
            SinkTarget::Spawn
        } else {
            SinkTarget::default_file(std::path::Path::new("runs"))
        };
        let rec = viz::sink::open("dlo-servo", &target).map_err(|e| e.to_string())?;
        let info = viz::RunInfo::from_config(config, ground_truth);
        let logger = RolloutLogger::new(rec, &info).map_err(|e| e.to_string())?;
        Ok(Some(Self {
            logger,
            target,
            errors: 0,
        }))
    }

    /// A recording written to the file `path` (for commands that record without the run's
    /// options, such as `expert --record`).
    pub fn to_file(
        path: &std::path::Path,
        config: &dlo_config::Config,
        ground_truth: Option<dlo_config::Material>,
    ) -> Result<Self, String> {
        let target = SinkTarget::Record(path.to_path_buf());
        let rec = viz::sink::open("dlo-servo", &target).map_err(|e| e.to_string())?;
        let info = viz::RunInfo::from_config(config, ground_truth);
        let logger = RolloutLogger::new(rec, &info).map_err(|e| e.to_string())?;
        Ok(Self {
            logger,
            target,
            errors: 0,
        })
    }

    /// Where the recording goes, for the summary.
    pub fn describe(&self) -> String {
        match &self.target {
            SinkTarget::Record(p) => format!("{} (open with `rerun {}`)", p.display(), p.display()),
            SinkTarget::Connect(url) => format!("streamed to {url}"),
            SinkTarget::Spawn => "streamed to a spawned viewer".into(),
        }
    }

    fn check(&mut self, r: Result<(), viz::VizError>) {
        if let Err(e) = r {
            if self.errors == 0 {
                tracing::error!("recording: {e} (the run goes on; further errors are counted)");
            }
            self.errors += 1;
        }
    }

    /// Logs one tick.
    pub fn tick(&mut self, t: &TickTelemetry) {
        let r = self.logger.tick(t);
        self.check(r);
    }

    /// Logs one event.
    pub fn event(&mut self, e: &ServoEvent) {
        let r = self.logger.event(e);
        self.check(r);
    }

    /// Logs the DLO world as placed.
    pub fn world_setup(&mut self, w: &viz::WorldSetup) {
        let r = self.logger.world_setup(w);
        self.check(r);
    }

    /// Logs the DLO's shape.
    pub fn dlo(&mut self, d: &viz::DloSample) {
        let r = self.logger.dlo(d);
        self.check(r);
    }

    /// Logs something the DLO world noticed.
    pub fn world_note(&mut self, n: &viz::WorldNote) {
        let r = self.logger.world_note(n);
        self.check(r);
    }

    /// Logs the ring drop counters with the next flush.
    pub fn set_drops(&mut self, telemetry: u64, events: u64) {
        self.logger.set_drops(telemetry, events);
    }

    /// Records how full the telemetry and event rings were when read.
    pub fn set_ring_fill(&mut self, telemetry: usize, events: usize) {
        self.logger.set_ring_fill(telemetry, events);
    }

    /// Logs one of the worker's reports.
    pub fn worker_report(&mut self, r: WorkerReport) {
        let rec = convert(r);
        let res = self.logger.worker(&rec);
        self.check(res);
    }

    /// Flushes and closes; returns a summary line.
    pub fn finish(self) -> String {
        let where_ = self.describe();
        let errors = self.errors;
        match self.logger.finish() {
            Ok(s) => format!(
                "{where_}: {} ticks, {} events, {} observations, {} chunks{}",
                s.ticks,
                s.events,
                s.observations,
                s.chunks,
                if errors > 0 {
                    format!(", {errors} logging errors")
                } else {
                    String::new()
                }
            ),
            Err(e) => format!("{where_}: not flushed: {e}"),
        }
    }
}

fn convert(r: WorkerReport) -> WorkerRecord {
    match r {
        WorkerReport::Observation {
            t,
            frames,
            material,
            pooled,
        } => WorkerRecord::Observation(ObservationRecord {
            t,
            frames: frames
                .into_iter()
                .map(|(camera, img)| Frame {
                    camera,
                    width: img.width as u32,
                    height: img.height as u32,
                    rgb: img.data,
                })
                .collect(),
            material: material.map(|m| m.to_vec()).unwrap_or_default(),
            pooled,
        }),
        WorkerReport::Chunk {
            chunk,
            t_push,
            inpainted,
            queue_horizon_s,
        } => WorkerRecord::Chunk(ChunkRecord {
            seq: chunk.seq,
            t_obs: chunk.t_obs,
            t_push,
            dt_s: chunk.dt,
            joints: (0..chunk.len).map(|i| chunk.joints(i)).collect(),
            inpainted,
            condition: chunk
                .condition
                .material
                .iter()
                .chain(&chunk.condition.task)
                .copied()
                .collect(),
            latency_s: chunk.latency.total_s,
            queue_horizon_s,
        }),
    }
}
