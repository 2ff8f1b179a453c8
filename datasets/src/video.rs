//! Camera streams as H.264 video files, written and read through the `ffmpeg` program.
//!
//! Both trainers' video layouts are written the way their own tools write them: RoboManipBaselines'
//! `.rmb` episodes through `ffmpeg` with libx264 (its `videoio` helper), LeRobot's through
//! libav (PyAV). Running the same program keeps the files what their readers expect without
//! binding a C library into the build; `ffmpeg` is a runtime dependency of the video layouts
//! only (Debian: `apt-get install ffmpeg`), and a missing program is an error that says so.
//!
//! Frames are piped to the encoder as they arrive, so an episode's video never sits in memory.
//! Every stream has a constant frame rate and its first frame at time 0, so frame `k` has the
//! presentation time `k / fps`, as LeRobot's timestamp-based decoder requires; [`Profile::Lerobot`]
//! also has no B-frames and a key frame every second frame, as LeRobot's own writer sets
//! (`g = 2`), for random access. H.264 in 4:2:0 is lossy: a round trip is within the codec's
//! error, not bit-exact (the tests state the bound).

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::thread::JoinHandle;

use crate::error::{DatasetError, Result};

/// The program run for encoding and decoding.
pub const FFMPEG: &str = "ffmpeg";
/// The program run for a file's stream parameters.
pub const FFPROBE: &str = "ffprobe";

/// Which trainer's encoder settings a stream follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    /// RoboManipBaselines' `videoio.videosave`: libx264, `preset slow`, yuv420p, default CRF.
    Rmb,
    /// LeRobot's layout with H.264 (one of the codecs its writer offers): yuv420p, a key frame
    /// every 2 frames, no B-frames, so a frame decodes by its timestamp alone.
    Lerobot,
    /// RoboManipBaselines' depth stream (`videoio.uint16save`): millimetres as 16 bits folded
    /// into the planes of a lossless 4:4:4 H.264 stream, see [`fold_depth_mm`].
    RmbDepth,
}

impl Profile {
    /// The raw frames the encoder is fed: RGB, or the three planes of a depth stream.
    fn input_pix_fmt(self) -> &'static str {
        match self {
            Profile::Rmb | Profile::Lerobot => "rgb24",
            Profile::RmbDepth => "yuv444p",
        }
    }

    fn encoder_args(self) -> &'static [&'static str] {
        match self {
            Profile::Rmb => &["-c:v", "libx264", "-preset", "slow", "-pix_fmt", "yuv420p"],
            // CRF 0 is lossless in 8 bits: every millimetre comes back.
            Profile::RmbDepth => &[
                "-c:v",
                "libx264",
                "-preset",
                "slow",
                "-profile:v",
                "high444",
                "-crf",
                "0",
                "-pix_fmt",
                "yuv444p",
            ],
            Profile::Lerobot => &[
                "-c:v", "libx264", "-preset", "medium", "-crf", "23", "-g", "2", "-bf", "0",
                "-pix_fmt", "yuv420p",
            ],
        }
    }
}

/// Why a program could not be started, in words that name the fix.
fn spawn_error(program: &str, path: &Path, e: std::io::Error) -> DatasetError {
    if e.kind() == std::io::ErrorKind::NotFound {
        DatasetError::invalid(
            path,
            format!(
                "the video layouts need the `{program}` program, which is not on PATH: install \
                 ffmpeg (Debian/Ubuntu: `apt-get install ffmpeg`), or choose a layout with the \
                 images inside (LeRobot's PNG images, RMB's single-file .hdf5)"
            ),
        )
    } else {
        DatasetError::invalid(path, format!("cannot run `{program}`: {e}"))
    }
}

/// A command for `program` whose child inherits only its standard streams. The HDF5 library
/// opens its files without close-on-exec; an encoder that inherited one would hold that file's
/// lock for as long as it runs, and a reader opening the committed episode meanwhile would be
/// refused.
fn command(program: &str) -> Command {
    use std::os::unix::process::CommandExt;
    /// `CLOSE_RANGE_CLOEXEC` (Linux 5.11): mark the range close-on-exec rather than close it,
    /// so that the pipe through which the standard library learns of a failed `exec` stays.
    const CLOSE_RANGE_CLOEXEC: u32 = 1 << 2;
    let mut c = Command::new(program);
    // SAFETY: between fork and exec the closure only makes `close_range`/`fcntl` system calls,
    // which are async-signal-safe, and touches no memory of the parent.
    unsafe {
        c.pre_exec(|| {
            if libc::syscall(libc::SYS_close_range, 3u32, u32::MAX, CLOSE_RANGE_CLOEXEC) != 0 {
                // Older kernels: descriptor by descriptor.
                for fd in 3..4096 {
                    libc::fcntl(fd, libc::F_SETFD, libc::FD_CLOEXEC);
                }
            }
            Ok(())
        });
    }
    c
}

/// Collects a child's stderr on a thread, so that a chatty child never blocks on a full pipe.
fn drain(mut r: impl Read + Send + 'static) -> JoinHandle<String> {
    std::thread::spawn(move || {
        let mut s = String::new();
        let _ = r.read_to_string(&mut s);
        s
    })
}

fn size_error(path: &Path, width: usize, height: usize) -> Option<DatasetError> {
    (width == 0 || height == 0 || !width.is_multiple_of(2) || !height.is_multiple_of(2)).then(
        || {
            DatasetError::invalid(
                path,
                format!(
                    "a {width}×{height} image cannot be H.264 4:2:0 video: width and height must \
                 be even and non-zero (choose another --image-size)"
                ),
            )
        },
    )
}

/// Whether `width`×`height` streams can be written here: the size is even and `ffmpeg` runs
/// with its libx264 encoder. A collection asks before its first episode, so that a missing
/// program is named before anything runs.
pub fn check_encoder(width: usize, height: usize) -> Result<()> {
    let program = Path::new(FFMPEG);
    if let Some(e) = size_error(program, width, height) {
        return Err(e);
    }
    let out = command(FFMPEG)
        .args(["-hide_banner", "-nostdin", "-encoders"])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| spawn_error(FFMPEG, program, e))?;
    if !String::from_utf8_lossy(&out.stdout).contains("libx264") {
        return Err(DatasetError::invalid(
            program,
            "this ffmpeg has no libx264 encoder, which the video layouts write with: install \
             a build with it (Debian's ffmpeg has it)",
        ));
    }
    Ok(())
}

/// An H.264 file being written, one RGB frame at a time.
#[derive(Debug)]
pub struct VideoWriter {
    path: PathBuf,
    width: usize,
    height: usize,
    frames: usize,
    child: Child,
    stdin: Option<ChildStdin>,
    stderr: Option<JoinHandle<String>>,
    /// A depth frame's planes, kept between frames.
    planes: Vec<u8>,
}

/// A depth in metres as RMB stores it: whole millimetres, `(1e3 · depth).astype(uint16)`, so
/// truncated (a stored value is at most 1 mm under the depth); what no 16 bits hold (over
/// 65.535 m) saturates, and a non-finite or negative depth (no return) is 0.
pub fn depth_to_mm(metres: f32) -> u16 {
    let mm = 1e3 * metres as f64;
    if mm.is_finite() && mm > 0.0 {
        mm.min(u16::MAX as f64) as u16
    } else {
        0
    }
}

/// Folds millimetres into the three planes of a yuv444p frame as `videoio`'s `uint16save` does,
/// so that its `uint16read` (RMB's reader) gets them back: the low byte in Y, mirrored
/// (`255 − low`) where the high byte is odd so that neighbouring values stay neighbours across
/// a carry, U zero, the high byte in V. `planes` is `3 · n` bytes for `n` depths.
pub fn fold_depth_mm(mm: impl Iterator<Item = u16>, planes: &mut [u8]) {
    let n = planes.len() / 3;
    let (y, rest) = planes.split_at_mut(n);
    let (u, v) = rest.split_at_mut(n);
    u.fill(0);
    for (k, d) in mm.take(n).enumerate() {
        let (high, low) = ((d >> 8) as u8, (d & 0xff) as u8);
        y[k] = if high % 2 == 1 { 255 - low } else { low };
        v[k] = high;
    }
}

/// The inverse of [`fold_depth_mm`]: millimetres from a yuv444p frame's planes.
pub fn unfold_depth_mm(planes: &[u8]) -> Vec<u16> {
    let n = planes.len() / 3;
    let (y, v) = (&planes[..n], &planes[2 * n..3 * n]);
    y.iter()
        .zip(v)
        .map(|(&low, &high)| {
            let low = if high % 2 == 1 { 255 - low } else { low };
            u16::from(high) << 8 | u16::from(low)
        })
        .collect()
}

impl VideoWriter {
    /// Starts the encoder for a `width`×`height` stream at `fps` frames per second into `path`
    /// (overwritten). Width and height must be even (4:2:0 chroma).
    pub fn create(
        path: &Path,
        width: usize,
        height: usize,
        fps: u32,
        profile: Profile,
    ) -> Result<Self> {
        if let Some(e) = size_error(path, width, height) {
            return Err(e);
        }
        if fps == 0 {
            return Err(DatasetError::invalid(path, "a video needs fps > 0"));
        }
        let size = format!("{width}x{height}");
        let rate = fps.to_string();
        let mut child = command(FFMPEG)
            .args(["-hide_banner", "-nostdin", "-loglevel", "error", "-y"])
            .args([
                "-f",
                "rawvideo",
                "-pix_fmt",
                profile.input_pix_fmt(),
                "-s",
                &size,
            ])
            .args(["-framerate", &rate, "-i", "pipe:0"])
            .args(profile.encoder_args())
            .args(["-r", &rate, "-f", "mp4"])
            .arg(path)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| spawn_error(FFMPEG, path, e))?;
        let stdin = child.stdin.take();
        let stderr = child.stderr.take().map(drain);
        Ok(Self {
            path: path.to_path_buf(),
            width,
            height,
            frames: 0,
            child,
            stdin,
            stderr,
            planes: Vec::new(),
        })
    }

    /// Appends one depth frame (a [`Profile::RmbDepth`] stream): `height · width` depths in
    /// metres, stored as RMB stores them, whole millimetres ([`depth_to_mm`]).
    pub fn push_depth(&mut self, metres: &[f32]) -> Result<()> {
        let n = self.width * self.height;
        if metres.len() != n {
            return Err(DatasetError::Frame {
                frame: self.frames,
                what: format!(
                    "{} depths for a {}×{} depth video ({n} expected)",
                    metres.len(),
                    self.width,
                    self.height
                ),
            });
        }
        let mut planes = std::mem::take(&mut self.planes);
        planes.resize(3 * n, 0);
        fold_depth_mm(metres.iter().map(|&m| depth_to_mm(m)), &mut planes);
        let r = self.push(&planes);
        self.planes = planes;
        r
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one frame: `height · width · 3` bytes of RGB, rows top to bottom.
    pub fn push(&mut self, rgb: &[u8]) -> Result<()> {
        if rgb.len() != self.width * self.height * 3 {
            return Err(DatasetError::Frame {
                frame: self.frames,
                what: format!(
                    "{} bytes of RGB for a {}×{} video ({} expected)",
                    rgb.len(),
                    self.width,
                    self.height,
                    self.width * self.height * 3
                ),
            });
        }
        let stdin = self.stdin.as_mut().expect("open until finished");
        if let Err(e) = stdin.write_all(rgb) {
            // The encoder died: its own words say why (a full disk, a bad path).
            self.stdin = None;
            let _ = self.child.wait();
            let said = self.stderr.take().and_then(|h| h.join().ok());
            return Err(DatasetError::invalid(
                &self.path,
                format!(
                    "the video encoder stopped at frame {}: {}",
                    self.frames,
                    said.filter(|s| !s.trim().is_empty())
                        .unwrap_or_else(|| e.to_string())
                        .trim()
                ),
            ));
        }
        self.frames += 1;
        Ok(())
    }

    /// Ends the stream and waits for the file to be complete; returns its frame count.
    pub fn finish(mut self) -> Result<usize> {
        drop(self.stdin.take());
        let status = self
            .child
            .wait()
            .map_err(|e| DatasetError::io(&self.path, e))?;
        let said = self
            .stderr
            .take()
            .and_then(|h| h.join().ok())
            .unwrap_or_default();
        if !status.success() {
            return Err(DatasetError::invalid(
                &self.path,
                format!("the video encoder failed ({status}): {}", said.trim()),
            ));
        }
        Ok(self.frames)
    }
}

impl Drop for VideoWriter {
    /// A writer dropped unfinished stops its encoder (its file is the caller's to remove).
    fn drop(&mut self) {
        if self.stdin.take().is_some() || self.stderr.is_some() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// A video file's stream, as `ffprobe` reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoInfo {
    /// Codec name (`h264`, `av1`, …).
    pub codec: String,
    /// Pixel format (`yuv420p`, …).
    pub pix_fmt: String,
    /// Width, pixels.
    pub width: usize,
    /// Height, pixels.
    pub height: usize,
    /// Frames per second (the stream's average rate).
    pub fps: f64,
    /// Every frame's presentation time, s, in decoding order of presentation.
    pub timestamps: Vec<f64>,
}

fn ratio(s: &str) -> Option<f64> {
    match s.split_once('/') {
        Some((n, d)) => {
            let (n, d): (f64, f64) = (n.parse().ok()?, d.parse().ok()?);
            (d != 0.0).then_some(n / d)
        }
        None => s.parse().ok(),
    }
}

/// The first video stream of `path`: codec, size, rate and every frame's timestamp.
pub fn probe(path: &Path) -> Result<VideoInfo> {
    let out = command(FFPROBE)
        .args(["-v", "error", "-select_streams", "v:0"])
        .args([
            "-show_entries",
            "stream=codec_name,pix_fmt,width,height,avg_frame_rate:frame=pts_time",
        ])
        .args(["-of", "default=noprint_wrappers=1"])
        .arg(path)
        .stdin(Stdio::null())
        .output()
        .map_err(|e| spawn_error(FFPROBE, path, e))?;
    if !out.status.success() {
        return Err(DatasetError::invalid(
            path,
            format!(
                "not a readable video: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let mut info = VideoInfo {
        codec: String::new(),
        pix_fmt: String::new(),
        width: 0,
        height: 0,
        fps: 0.0,
        timestamps: Vec::new(),
    };
    for line in text.lines() {
        let Some((key, value)) = line.split_once('=') else {
            continue;
        };
        match key {
            "codec_name" => info.codec = value.to_string(),
            "pix_fmt" => info.pix_fmt = value.to_string(),
            "width" => info.width = value.parse().unwrap_or(0),
            "height" => info.height = value.parse().unwrap_or(0),
            "avg_frame_rate" => info.fps = ratio(value).unwrap_or(0.0),
            "pts_time" => {
                let t = value.parse().map_err(|_| {
                    DatasetError::invalid(path, format!("a frame without a timestamp ({value})"))
                })?;
                info.timestamps.push(t);
            }
            _ => {}
        }
    }
    if info.width == 0 || info.height == 0 {
        return Err(DatasetError::invalid(path, "no video stream"));
    }
    Ok(info)
}

/// Every frame of `path` decoded to RGB (`height · width · 3` bytes each, rows top to bottom),
/// with the stream's parameters.
pub fn read_rgb(path: &Path) -> Result<(VideoInfo, Vec<Vec<u8>>)> {
    decode(path, "rgb24", 3)
}

/// Every frame of `path` decoded to raw `pix_fmt` frames of `bytes_per_pixel · width · height`.
fn decode(path: &Path, pix_fmt: &str, bytes_per_pixel: usize) -> Result<(VideoInfo, Vec<Vec<u8>>)> {
    let info = probe(path)?;
    let out = command(FFMPEG)
        .args(["-hide_banner", "-nostdin", "-loglevel", "error", "-i"])
        .arg(path)
        .args(["-map", "0:v:0", "-f", "rawvideo", "-pix_fmt", pix_fmt])
        .args(["-vsync", "passthrough", "pipe:1"])
        .stdin(Stdio::null())
        .output()
        .map_err(|e| spawn_error(FFMPEG, path, e))?;
    if !out.status.success() {
        return Err(DatasetError::invalid(
            path,
            format!(
                "the video decoder failed: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ));
    }
    let frame = info.width * info.height * bytes_per_pixel;
    if out.stdout.len() % frame != 0 {
        return Err(DatasetError::invalid(
            path,
            format!(
                "{} decoded bytes are not a whole number of {}×{} frames",
                out.stdout.len(),
                info.width,
                info.height
            ),
        ));
    }
    let frames = out.stdout.chunks_exact(frame).map(<[u8]>::to_vec).collect();
    Ok((info, frames))
}

/// Every frame of a depth video ([`Profile::RmbDepth`], or RMB's own) decoded to millimetres
/// (`height · width` each), with the stream's parameters.
pub fn read_depth_mm(path: &Path) -> Result<(VideoInfo, Vec<Vec<u16>>)> {
    let (info, frames) = decode(path, "yuv444p", 3)?;
    Ok((info, frames.iter().map(|f| unfold_depth_mm(f)).collect()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A moving gradient with a bright square: smooth enough for a codec, different each frame.
    fn frame(w: usize, h: usize, k: usize) -> Vec<u8> {
        let mut v = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let inside = (x + 2 * k) % w < w / 4 && y > h / 3 && y < 2 * h / 3;
                let base = ((x * 255) / w) as u8;
                v.extend([
                    if inside { 250 } else { base },
                    ((y * 255) / h) as u8,
                    (k * 9 % 256) as u8,
                ]);
            }
        }
        v
    }

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("dlo-video-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_stream_reads_back_frame_for_frame_within_the_codecs_error_at_exact_timestamps() {
        let d = tmp("round");
        let (w, h, n, fps) = (64, 48, 25, 10);
        for profile in [Profile::Rmb, Profile::Lerobot] {
            let path = d.join(format!("{profile:?}.mp4"));
            let mut v = VideoWriter::create(&path, w, h, fps, profile).unwrap();
            let sent: Vec<Vec<u8>> = (0..n).map(|k| frame(w, h, k)).collect();
            for f in &sent {
                v.push(f).unwrap();
            }
            assert_eq!(v.finish().unwrap(), n);
            let (info, got) = read_rgb(&path).unwrap();
            assert_eq!(
                (info.codec.as_str(), info.pix_fmt.as_str()),
                ("h264", "yuv420p")
            );
            assert_eq!((info.width, info.height), (w, h));
            assert!((info.fps - fps as f64).abs() < 1e-9, "{}", info.fps);
            assert_eq!(got.len(), n, "{profile:?}: every frame, none repeated");
            // Frame k is presented at k / fps (LeRobot's decoder allows 1e-4 s).
            for (k, t) in info.timestamps.iter().enumerate() {
                assert!(
                    (t - k as f64 / fps as f64).abs() < 1e-4,
                    "{profile:?} {k}: {t}"
                );
            }
            // Within the codec's error: mean absolute error per byte under 4 levels of 255,
            // and each frame closest to the frame it was made from.
            for (k, g) in got.iter().enumerate() {
                let err = |a: &[u8], b: &[u8]| {
                    a.iter()
                        .zip(b)
                        .map(|(&x, &y)| (x as f64 - y as f64).abs())
                        .sum::<f64>()
                        / a.len() as f64
                };
                let e = err(g, &sent[k]);
                assert!(e < 4.0, "{profile:?} frame {k}: mean error {e:.2}");
                for (j, s) in sent.iter().enumerate() {
                    if j != k {
                        assert!(err(g, s) > e, "{profile:?}: frame {k} is nearer {j}");
                    }
                }
            }
        }
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn the_depth_folding_is_videoios_and_undoes_itself() {
        // Worked by hand from uint16save: 0x0102 (high 1, odd) → Y 255 − 2 = 253, V 1;
        // 0x0203 (high 2, even) → Y 3, V 2.
        let mut planes = vec![9; 6];
        fold_depth_mm([0x0102u16, 0x0203].into_iter(), &mut planes);
        assert_eq!(planes, [253, 3, 0, 0, 1, 2]);
        let all: Vec<u16> = (0..=u16::MAX).collect();
        let mut planes = vec![0; 3 * all.len()];
        fold_depth_mm(all.iter().copied(), &mut planes);
        assert_eq!(unfold_depth_mm(&planes), all);
        // Neighbouring values stay neighbours in Y across a carry (255 → 256).
        assert_eq!((planes[255], planes[256]), (255, 255));
        assert_eq!(depth_to_mm(1.2345), 1234, "truncated, as astype(uint16)");
        assert_eq!(depth_to_mm(0.0), 0);
        assert_eq!(depth_to_mm(f32::NAN), 0);
        assert_eq!(depth_to_mm(-1.0), 0);
        assert_eq!(depth_to_mm(1e6), u16::MAX);
    }

    #[test]
    fn a_depth_stream_is_lossless_to_the_millimetre() {
        let d = tmp("depth");
        let (w, h, n) = (48, 32, 12);
        let path = d.join("front_depth_image.rmb.mp4");
        let mut v = VideoWriter::create(&path, w, h, 10, Profile::RmbDepth).unwrap();
        // Every high byte's parity and carries between neighbours: a ramp from 0 to 6.5 m
        // that moves each frame, and pixels with no return.
        let sent: Vec<Vec<f32>> = (0..n)
            .map(|k| {
                (0..w * h)
                    .map(|i| {
                        if i % 17 == 0 {
                            0.0
                        } else {
                            ((i * 4243 + k * 977) % 6500) as f32 * 1e-3 + 0.0004
                        }
                    })
                    .collect()
            })
            .collect();
        for f in &sent {
            v.push_depth(f).unwrap();
        }
        assert_eq!(v.finish().unwrap(), n);
        let (info, got) = read_depth_mm(&path).unwrap();
        assert_eq!(
            (info.codec.as_str(), info.pix_fmt.as_str()),
            ("h264", "yuv444p")
        );
        assert_eq!(got.len(), n);
        for (g, s) in got.iter().zip(&sent) {
            let want: Vec<u16> = s.iter().map(|&m| depth_to_mm(m)).collect();
            assert_eq!(g, &want, "every millimetre back");
        }
        let e = VideoWriter::create(&d.join("x.mp4"), w, h, 10, Profile::RmbDepth)
            .unwrap()
            .push_depth(&[1.0; 3])
            .unwrap_err();
        assert!(e.to_string().contains("3 depths"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn odd_sizes_and_wrong_frames_are_refused_by_name() {
        let d = tmp("bad");
        let e = VideoWriter::create(&d.join("a.mp4"), 33, 24, 10, Profile::Rmb).unwrap_err();
        assert!(e.to_string().contains("must be even"), "{e}");
        let e = check_encoder(32, 25).unwrap_err();
        assert!(e.to_string().contains("32×25"), "{e}");
        check_encoder(32, 24).unwrap();
        let mut v = VideoWriter::create(&d.join("b.mp4"), 32, 24, 10, Profile::Rmb).unwrap();
        let e = v.push(&[0; 10]).unwrap_err();
        assert!(e.to_string().contains("10 bytes of RGB"), "{e}");
        drop(v);
        let e = probe(&d.join("missing.mp4")).unwrap_err();
        assert!(e.to_string().contains("not a readable video"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn a_missing_program_is_named_with_how_to_install_it() {
        let e = spawn_error(
            FFMPEG,
            Path::new("x.mp4"),
            std::io::Error::from(std::io::ErrorKind::NotFound),
        );
        let s = e.to_string();
        assert!(
            s.contains("`ffmpeg`") && s.contains("apt-get install ffmpeg"),
            "{s}"
        );
    }
}
