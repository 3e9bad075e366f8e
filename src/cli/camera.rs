//! `r2rgen camera publish`: a camera process that publishes frames into
//! the iceoryx2 camera service (feature `iceoryx2`), from a source
//! bundle's recording (the replay publisher: hardware-free tests and
//! rehearsals of the deploy loop) or synthetic frames of a profile's size
//! (transfer figures). The Femto Bolt itself is published by
//! `tools/femto_bolt_publish.py` on the same wire format.

use std::path::PathBuf;

use clap::{Args, Subcommand};

/// `r2rgen camera` subcommands.
#[derive(Subcommand)]
pub enum CameraCmd {
    /// Publish frames into the iceoryx2 camera service: a bundle's recording (default: place_bottle recorded in the sim) or synthetic frames; prints a JSON summary.
    Publish(PublishArgs),
}

/// `r2rgen camera publish` arguments.
#[derive(Args)]
pub struct PublishArgs {
    /// A source bundle whose recording is replayed (only setup.toml and the MCAP are read).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// Which of the bundle's recordings (0 = recording.mcap).
    #[arg(long, default_value_t = 0)]
    pub replay: usize,
    /// Synthetic frames of this camera profile's depth size instead of a recording (e.g. femto_bolt_nfov).
    #[arg(long, conflicts_with = "bundle")]
    pub synthetic: Option<String>,
    /// Synthetic colour size WxH (e.g. 1280x720: not registered to depth); default: registered to depth.
    #[arg(long, requires = "synthetic")]
    pub colour: Option<String>,
    /// The service (default r2rgen/camera/CAMERA).
    #[arg(long)]
    pub service: Option<String>,
    /// The rig camera name the frames carry (default: the bundle's camera; synthetic: head).
    #[arg(long)]
    pub camera: Option<String>,
    /// Frames per second (default: the recording's rate; synthetic: 30).
    #[arg(long)]
    pub rate: Option<f64>,
    /// Times the recording is sent (0 = until Ctrl-C).
    #[arg(long, default_value_t = 1)]
    pub loops: u64,
    /// Stop after this many frames.
    #[arg(long)]
    pub frames: Option<u64>,
    /// Seconds to wait for a subscriber before the first frame (0: do not wait).
    #[arg(long, default_value_t = 10.0)]
    pub wait_subscriber: f64,
    /// iceoryx2 root directory (default /tmp/iceoryx2).
    #[arg(long)]
    pub iox_root: Option<PathBuf>,
    /// iceoryx2 shared-memory file prefix (default iox2_).
    #[arg(long)]
    pub iox_prefix: Option<String>,
    /// Seed of the sim recording (the default source).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Dispatch.
pub fn camera(cmd: &CameraCmd) -> anyhow::Result<()> {
    match cmd {
        CameraCmd::Publish(a) => publish::publish(a),
    }
}

#[cfg(not(feature = "iceoryx2"))]
mod publish {
    use super::super::user;
    use anyhow::anyhow;

    pub fn publish(_: &super::PublishArgs) -> anyhow::Result<()> {
        Err(user(anyhow!(
            "this r2rgen was built without the camera service: cargo build --release --features iceoryx2"
        )))
    }
}

#[cfg(feature = "iceoryx2")]
mod publish {
    use std::time::{Duration, Instant};

    use anyhow::{Context, anyhow};
    use serde::Serialize;

    use r2rgen::camera::{PinholeIntrinsics, builtin_profile};
    use r2rgen::drivers::iox::{FrameHeader, FramePublisher, IoxConfig, monotonic_ns};
    use r2rgen::source::bundle::Bundle;

    use super::super::{interrupted, print_json, user};
    use super::PublishArgs;

    /// What is sent: per frame the depth (mm) and colour bytes.
    struct Source {
        camera: String,
        profile: String,
        k: PinholeIntrinsics,
        rate_hz: f64,
        colour_size: (u32, u32),
        registered: bool,
        frames: Vec<(Vec<u16>, Vec<u8>)>,
    }

    #[derive(Serialize)]
    struct Summary {
        service: String,
        camera: String,
        profile: String,
        depth: [u32; 2],
        colour: Option<[u32; 2]>,
        colour_registered: bool,
        bytes_per_frame: usize,
        frames_sent: u64,
        deliveries: u64,
        rate_hz: f64,
        achieved_hz: Option<f64>,
        interrupted: bool,
    }

    fn parse_size(s: &str) -> anyhow::Result<(u32, u32)> {
        let (w, h) = s
            .split_once('x')
            .ok_or_else(|| user(anyhow!("--colour {s:?}: expected WxH, e.g. 1280x720")))?;
        let p = |v: &str| {
            v.parse::<u32>()
                .ok()
                .filter(|v| (1..=r2rgen::drivers::iox::MAX_SIDE).contains(v))
                .ok_or_else(|| user(anyhow!("--colour {s:?}: sides are 1 to 4096 pixels")))
        };
        Ok((p(w)?, p(h)?))
    }

    fn synthetic(a: &PublishArgs, profile: &str) -> anyhow::Result<Source> {
        let p = builtin_profile(profile).map_err(user)?;
        let k = p.intrinsics;
        let (colour_size, registered) = match &a.colour {
            Some(s) => {
                let c = parse_size(s)?;
                (c, c == (k.width, k.height))
            }
            None => ((k.width, k.height), true),
        };
        // a tilted plane whose depth moves per frame, some pixels without return
        let frames = (0..30u32)
            .map(|f| {
                let depth = (0..k.height)
                    .flat_map(|v| {
                        (0..k.width).map(move |u| {
                            if (u + v + f) % 17 == 0 {
                                0
                            } else {
                                (800 + u / 2 + v + 10 * f) as u16
                            }
                        })
                    })
                    .collect();
                let colour = (0..colour_size.0 * colour_size.1 * 3)
                    .map(|i| (i.wrapping_mul(7) + f) as u8)
                    .collect();
                (depth, colour)
            })
            .collect();
        Ok(Source {
            camera: a.camera.clone().unwrap_or_else(|| "head".into()),
            profile: p.name.clone(),
            k,
            rate_hz: a.rate.unwrap_or(30.0),
            colour_size,
            registered,
            frames,
        })
    }

    fn recorded(a: &PublishArgs) -> anyhow::Result<Source> {
        let (setup, rec) = match &a.bundle {
            Some(dir) => Bundle::read_recording(dir, a.replay).map_err(user)?,
            None => {
                let task = super::super::generate::load_task("place_bottle")?;
                let camera = task
                    .cameras
                    .first()
                    .cloned()
                    .ok_or_else(|| anyhow!("place_bottle names no camera"))?;
                eprintln!(
                    "recording place_bottle's source in the sim (seed {}) ...",
                    a.seed
                );
                let rig = super::super::load_rig(&task.robot, "task place_bottle robot")?;
                let mut b = super::super::generate::record_source(&task, &rig, &camera, 1, a.seed)?;
                (b.setup, b.recordings.swap_remove(0))
            }
        };
        let k = setup.camera.profile.intrinsics;
        if rec.frames.is_empty() {
            return Err(user(anyhow!("the recording has no frames")));
        }
        Ok(Source {
            camera: a
                .camera
                .clone()
                .unwrap_or_else(|| setup.camera.name.clone()),
            profile: setup.camera.profile.name.clone(),
            k,
            rate_hz: a.rate.unwrap_or(setup.rate_hz),
            colour_size: (k.width, k.height),
            registered: true,
            frames: rec
                .frames
                .into_iter()
                .map(|f| (f.depth_mm, f.colour.into_iter().flatten().collect()))
                .collect(),
        })
    }

    pub fn publish(a: &PublishArgs) -> anyhow::Result<()> {
        if let Some(r) = a.rate
            && !(r.is_finite() && r > 0.0 && r <= 1000.0)
        {
            return Err(user(anyhow!(
                "--rate {r}: 0 < rate <= 1000 frames per second"
            )));
        }
        let src = match &a.synthetic {
            Some(p) => synthetic(a, p)?,
            None => recorded(a)?,
        };
        let cfg = IoxConfig {
            service: a
                .service
                .clone()
                .unwrap_or_else(|| IoxConfig::for_camera(&src.camera).service),
            root: a.iox_root.clone(),
            prefix: a.iox_prefix.clone(),
        };
        let bytes = 2 * (src.k.width * src.k.height) as usize
            + 3 * (src.colour_size.0 * src.colour_size.1) as usize;
        let publisher = FramePublisher::create(&cfg, bytes).map_err(user)?;
        let wait = Duration::from_secs_f64(a.wait_subscriber.max(0.0));
        let t_wait = Instant::now();
        while publisher.subscribers() == 0 && t_wait.elapsed() < wait {
            if r2rgen::interrupt::requested() {
                return Err(interrupted());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        if publisher.subscribers() == 0 && !wait.is_zero() {
            eprintln!(
                "no subscriber on {} after {:.1} s; publishing anyway",
                cfg.service, a.wait_subscriber
            );
        }
        let period = Duration::from_secs_f64(1.0 / src.rate_hz);
        let total = match (a.loops, a.frames) {
            (0, None) => u64::MAX,
            (0, Some(n)) => n,
            (l, n) => (l.saturating_mul(src.frames.len() as u64)).min(n.unwrap_or(u64::MAX)),
        };
        let (mut sent, mut deliveries) = (0u64, 0u64);
        let t0 = Instant::now();
        let mut stopped = false;
        while sent < total {
            if r2rgen::interrupt::requested() {
                stopped = true;
                break;
            }
            std::thread::sleep(
                (t0 + period * sent as u32).saturating_duration_since(Instant::now()),
            );
            let (depth, colour) = &src.frames[(sent % src.frames.len() as u64) as usize];
            let header = FrameHeader::new(
                &src.camera,
                &src.profile,
                &src.k,
                src.rate_hz,
                sent,
                monotonic_ns(),
                if colour.is_empty() {
                    (0, 0)
                } else {
                    src.colour_size
                },
                src.registered,
            );
            deliveries += publisher
                .send(&header, depth, colour)
                .with_context(|| format!("frame {sent}"))? as u64;
            sent += 1;
        }
        let secs = t0.elapsed().as_secs_f64();
        print_json(&Summary {
            service: cfg.service.clone(),
            camera: src.camera.clone(),
            profile: src.profile.clone(),
            depth: [src.k.width, src.k.height],
            colour: (src.colour_size.0 > 0).then_some([src.colour_size.0, src.colour_size.1]),
            colour_registered: src.registered,
            bytes_per_frame: bytes,
            frames_sent: sent,
            deliveries,
            rate_hz: src.rate_hz,
            achieved_hz: (sent > 1 && secs > 0.0).then(|| (sent - 1) as f64 / secs),
            interrupted: stopped,
        })?;
        if stopped {
            return Err(interrupted());
        }
        Ok(())
    }
}
