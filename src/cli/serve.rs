//! `r2rgen serve`: the docking-point service. A site file
//! (`configs/site/*.toml`, [`r2rgen::service::SiteConfig`]) maps docking
//! points to a task, a policy and a deploy config; models are loaded and
//! warmed once at start and kept. Over zenoh (cargo feature `zenoh`) it
//! takes dock events, stops, emergency stops and generation requests,
//! publishes its status a few times a second, acknowledges every request
//! and publishes every accepted one's result, answers health queries, and
//! holds a liveliness token while it runs. The key table is in the README.

use std::path::PathBuf;

use clap::Args;

/// `r2rgen serve` arguments; each flag overrides the site's field.
#[derive(Args, Clone)]
pub struct ServeArgs {
    /// The site file (configs/site/*.toml); default: the built-in one
    /// (configs/site/lab.toml spells it out).
    #[arg(long, value_name = "FILE")]
    pub site: Option<PathBuf>,
    /// Backend of every point: sim, ur5e, piper, dual_piper (site `backend`).
    #[arg(long)]
    pub backend: Option<String>,
    /// A driver backend against the built-in fakes (site `fake`).
    #[arg(long)]
    pub fake: bool,
    /// The clock of every point's episodes: virtual or wall (site `clock`;
    /// default: a point's deploy config's, else wall on a driver backend).
    #[arg(long, value_parser = ["virtual", "wall"])]
    pub clock: Option<String>,
    /// zenoh endpoints to listen on, replacing the site's (tcp/HOST:PORT).
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// zenoh endpoints to connect to, replacing the site's (tcp/HOST:PORT).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// The robot's name in the keys (site `robot`).
    #[arg(long)]
    pub robot: Option<String>,
    /// The key prefix (site `prefix`).
    #[arg(long)]
    pub prefix: Option<String>,
    /// Each request's deployment log as DIR/REQUEST_ID.mcap (site `log_dir`).
    #[arg(long, value_name = "DIR")]
    pub log_dir: Option<PathBuf>,
}

#[cfg(not(feature = "zenoh"))]
/// Runs `r2rgen serve`: this build has no zenoh.
pub fn serve(_: &ServeArgs) -> anyhow::Result<()> {
    Err(super::user(anyhow::anyhow!(
        "this r2rgen was built without the docking-point service: cargo build --release --features zenoh"
    )))
}

#[cfg(feature = "zenoh")]
pub use imp::serve;

#[cfg(feature = "zenoh")]
mod imp {
    use std::collections::{HashMap, HashSet, VecDeque};
    use std::path::{Path, PathBuf};
    use std::sync::mpsc;
    use std::sync::{Arc, Mutex};
    use std::time::{Duration, Instant};

    use anyhow::anyhow;
    use nalgebra::{Isometry3, Vector3};
    use r2rgen::runtime::{ChunkPolicy, LoopState, Progress, StopHandle};
    use r2rgen::service::{
        Ack, BUILTIN_SITE, DockRequest, GenerateRequest, Keys, PROTOCOL_VERSION, ResultMessage,
        SiteConfig, Status, StopMessage, best_request_id, dock_from_base, outside_tolerance,
        payload_text,
    };
    use zenoh::Wait;
    use zenoh::query::Query;

    use super::super::deploy::{self, DeployArgs, EpisodeRun, Plan};
    use super::super::user;
    use super::ServeArgs;

    /// Results kept for health queries (a client that reconnects reads its result there).
    const RECENT: usize = 16;

    /// A docking point, resolved: its plan, its model kept loaded, where
    /// the sim docks, how far the base may stop from the point.
    struct Point {
        id: String,
        plan: Arc<Plan>,
        /// The kept model (`None` for the expert, or while an episode has it).
        policy: Option<Box<dyn ChunkPolicy>>,
        map_from_dock: Option<[f64; 3]>,
        tolerance: [f64; 3],
        /// The sim's default dock: `world_from_mobile_base`.
        world_from_dock: Isometry3<f64>,
        load_ms: Option<f64>,
        warm_ms: Option<f64>,
    }

    /// What the service is doing.
    #[derive(Clone)]
    enum Busy {
        Idle,
        Episode {
            request_id: String,
            point: String,
            at: Instant,
            max_ticks: usize,
        },
        Generating {
            request_id: String,
            at: Instant,
            /// Demos done and the total, as generation reports them.
            demos: Arc<Mutex<Option<[usize; 2]>>>,
        },
    }

    /// State shared by the callbacks, the status publisher and the main loop.
    struct Shared {
        busy: Busy,
        /// A latched emergency stop's reason (cleared by `reset`).
        estop: Option<String>,
        recent: VecDeque<ResultMessage>,
        /// Per model point: whether its model is loaded and kept (false
        /// while an episode holds it, or after a panic dropped it).
        kept: HashMap<String, bool>,
    }

    /// What the main loop is told.
    enum Event {
        Dock {
            bytes: Vec<u8>,
            query: Option<Query>,
            at: Instant,
        },
        Generate {
            bytes: Vec<u8>,
            query: Option<Query>,
            at: Instant,
        },
        Reset {
            query: Option<Query>,
        },
        Done {
            result: ResultMessage,
            point: Option<(String, Option<Box<dyn ChunkPolicy>>)>,
        },
    }

    fn lock(s: &Mutex<Shared>) -> std::sync::MutexGuard<'_, Shared> {
        s.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn json<T: serde::Serialize>(v: &T) -> Vec<u8> {
        serde_json::to_vec(v).unwrap_or_default()
    }

    /// The site with the flags applied, checked; its path (`None`: built-in).
    fn site(a: &ServeArgs) -> anyhow::Result<(SiteConfig, Option<PathBuf>)> {
        let (mut s, path) = match &a.site {
            Some(p) => (SiteConfig::load(p).map_err(user)?, Some(p.clone())),
            None => (
                SiteConfig::parse(BUILTIN_SITE, Path::new("<built-in site>")).map_err(user)?,
                None,
            ),
        };
        if let Some(b) = &a.backend {
            s.backend = b.clone();
        }
        if a.fake {
            s.fake = true;
        }
        if let Some(c) = &a.clock {
            use r2rgen::runtime::config::ClockKind;
            s.clock = Some(if c == "wall" {
                ClockKind::Wall
            } else {
                ClockKind::Virtual
            });
        }
        if !a.listen.is_empty() {
            s.zenoh.listen = Some(a.listen.clone());
        }
        if !a.connect.is_empty() {
            s.zenoh.connect = a.connect.clone();
        }
        if let Some(r) = &a.robot {
            s.robot = r.clone();
        }
        if let Some(p) = &a.prefix {
            s.prefix = p.clone();
        }
        s.generate_dirs = s
            .generate_dirs
            .iter()
            .map(|d| SiteConfig::resolve(path.as_deref(), d))
            .collect();
        if a.log_dir.is_some() {
            s.log_dir = a.log_dir.clone();
        } else if let Some(d) = &s.log_dir {
            s.log_dir = Some(SiteConfig::resolve(path.as_deref(), d));
        }
        // the flags are checked by the same rules as the file
        let shown = path
            .clone()
            .unwrap_or_else(|| PathBuf::from("<built-in site>"));
        let text = toml::to_string(&s).map_err(|e| anyhow!("site: {e}"))?;
        let s = SiteConfig::parse(&text, &shown).map_err(user)?;
        Ok((s, path))
    }

    /// Point `i` of the site resolved into a plan, its model loaded and warmed.
    fn point(s: &SiteConfig, site_path: Option<&Path>, i: usize) -> anyhow::Result<Point> {
        let p = &s.points[i];
        let shown = site_path
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "<built-in site>".into());
        let at = |e: anyhow::Error| user(anyhow!("{shown}: point[{i}] ({}): {e:#}", p.id));
        let args = DeployArgs {
            config: p.deploy.as_ref().map(|d| SiteConfig::resolve(site_path, d)),
            backend: Some(s.backend.clone()),
            fake: s.fake,
            clock: {
                use r2rgen::runtime::config::ClockKind;
                match s.clock {
                    Some(ClockKind::Wall) => Some("wall".into()),
                    Some(ClockKind::Virtual) => Some("virtual".into()),
                    // the built-in deploy config's virtual clock, refused by a
                    // driver backend: a controller talks in real time
                    None if p.deploy.is_none() && s.backend != "sim" => Some("wall".into()),
                    None => None,
                }
            },
            task: Some(SiteConfig::resolve_name(site_path, &p.task, &[])),
            policy: p
                .policy
                .as_ref()
                .map(|v| SiteConfig::resolve_name(site_path, v, &["expert"])),
            ..DeployArgs::default()
        };
        let (c, path) = deploy::resolve(&args).map_err(at)?;
        let plan = deploy::plan(c, &path).map_err(at)?;
        let world_from_dock =
            r2rgen::sim::SimRobot::docked(plan.rig.clone(), &r2rgen::sim::TableSpec::default())
                .map_err(|e| at(e.into()))?
                .world_from_mobile_base;
        let tolerance = p.tolerance.unwrap_or_else(|| {
            let r = plan
                .task
                .generation
                .base
                .unwrap_or(r2rgen::sim::task::Region {
                    x: [-0.05, 0.05],
                    y: [-0.10, 0.10],
                    yaw: [-0.15, 0.15],
                });
            let m = |v: [f64; 2]| v[0].abs().max(v[1].abs());
            [m(r.x), m(r.y), m(r.yaw)]
        });
        let (mut policy, mut load_ms, mut warm_ms) = (None, None, None);
        if let Some(dir) = &plan.model {
            let layout = r2rgen::dataset::StateLayout::for_rig(&plan.rig, plan.rotation);
            let processing = plan.profile.processing();
            let n = processing.points;
            let processor =
                r2rgen::camera::CameraAwareProcessor::new(plan.profile.intrinsics, processing)
                    .map_err(|e| at(e.into()))?;
            let t = Instant::now();
            let mut m =
                deploy::load_model(dir, &plan.c, &layout, &processor, plan.c.seed).map_err(at)?;
            load_ms = Some(t.elapsed().as_secs_f64() * 1e3);
            // warmed once on a neutral observation (the points at 1 m in
            // front of the camera, a zero row): the first dock pays nothing
            let t = Instant::now();
            let cloud = r2rgen::geom::PointCloud::from_xyz(vec![glam::Vec3::new(0.0, 0.0, 1.0); n]);
            let row = vec![0.0f32; layout.dims()];
            m.warm_up(&r2rgen::runtime::Observation {
                tick: 0,
                cloud: &cloud,
                state: &row,
            })
            .map_err(|e| at(e.into()))?;
            warm_ms = Some(t.elapsed().as_secs_f64() * 1e3);
            policy = Some(m);
        }
        Ok(Point {
            id: p.id.clone(),
            plan: Arc::new(plan),
            policy,
            map_from_dock: p.map_from_dock,
            tolerance,
            world_from_dock,
            load_ms,
            warm_ms,
        })
    }

    /// The zenoh session's configuration from the site.
    fn zenoh_config(s: &SiteConfig) -> anyhow::Result<zenoh::Config> {
        let z = &s.zenoh;
        let mut c = zenoh::Config::default();
        let set = |c: &mut zenoh::Config, k: &str, v: String| {
            c.insert_json5(k, &v)
                .map_err(|e| user(anyhow!("site: zenoh {k} = {v}: {e}")))
        };
        set(&mut c, "mode", format!("{:?}", z.mode))?;
        let listen = z.listen.clone().unwrap_or_else(|| {
            if z.mode == "client" {
                Vec::new()
            } else {
                // loopback unless the site says otherwise: an unauthenticated
                // peer on the network would dock the robot
                vec!["tcp/127.0.0.1:7447".into()]
            }
        });
        set(&mut c, "listen/endpoints", serde_json::to_string(&listen)?)?;
        set(
            &mut c,
            "connect/endpoints",
            serde_json::to_string(&z.connect)?,
        )?;
        set(
            &mut c,
            "scouting/multicast/enabled",
            z.multicast_scouting.to_string(),
        )?;
        Ok(c)
    }

    /// Replies to `query` (if the request came as a get) and publishes the ack.
    fn ack(session: &zenoh::Session, keys: &Keys, query: Option<Query>, a: &Ack) {
        let bytes = json(a);
        if let Some(q) = query {
            let key = q.key_expr().clone();
            if let Err(e) = q.reply(key, bytes.clone()).wait() {
                tracing::warn!("serve: reply to a query: {e}");
            }
        }
        if let Err(e) = session.put(&keys.ack, bytes).wait() {
            tracing::warn!("serve: ack: {e}");
        }
        // plain text: piped, this goes to journald
        let id = a.request_id.as_deref().unwrap_or("(none)");
        if a.accepted {
            tracing::info!(request = id, "serve: accepted {}", a.request);
        } else {
            tracing::warn!(
                request = id,
                "serve: refused {}: {}",
                a.request,
                a.reason.as_deref().unwrap_or("no reason given")
            );
        }
    }

    fn refusal(request: &str, id: Option<String>, reason: String) -> Ack {
        Ack {
            version: PROTOCOL_VERSION,
            request_id: id,
            request: request.into(),
            accepted: false,
            reason: Some(reason),
        }
    }

    /// The outcome word of an episode.
    fn outcome_of(state: LoopState, success: Option<bool>, reason: &str) -> &'static str {
        if state == LoopState::Faulted {
            "faulted"
        } else if reason.starts_with("stop requested") || reason.starts_with("emergency stop") {
            "stopped"
        } else if state == LoopState::Holding {
            "held"
        } else {
            match success {
                Some(true) => "success",
                Some(false) => "failed",
                None => "ended",
            }
        }
    }

    /// Runs `r2rgen serve` until Ctrl-C or SIGTERM.
    pub fn serve(a: &ServeArgs) -> anyhow::Result<()> {
        let started = Instant::now();
        let (s, site_path) = site(a)?;
        let keys = s.keys();
        eprintln!(
            "serve: {} docking point(s) on backend {}{}; loading ...",
            s.points.len(),
            s.backend,
            if s.fake { " (fakes)" } else { "" }
        );
        let mut points = HashMap::new();
        for i in 0..s.points.len() {
            let p = point(&s, site_path.as_deref(), i)?;
            if let (Some(l), Some(w)) = (p.load_ms, p.warm_ms) {
                eprintln!(
                    "serve: point {}: model loaded in {l:.0} ms, warmed in {w:.0} ms",
                    p.id
                );
            }
            points.insert(p.id.clone(), p);
        }
        if let Some(d) = &s.log_dir {
            std::fs::create_dir_all(d)
                .map_err(|e| user(anyhow!("log_dir {}: {e}", d.display())))?;
        }
        let session = zenoh::open(zenoh_config(&s)?)
            .wait()
            .map_err(|e| user(anyhow!("zenoh: cannot open the session: {e}")))?;
        let zerr = |what: &str, key: &str, e: zenoh::Error| anyhow!("zenoh: {what} {key}: {e}");
        let shared = Arc::new(Mutex::new(Shared {
            busy: Busy::Idle,
            estop: None,
            recent: VecDeque::new(),
            kept: points
                .values()
                .filter(|p| p.plan.model.is_some())
                .map(|p| (p.id.clone(), p.policy.is_some()))
                .collect(),
        }));
        let stop = StopHandle::new();
        let progress = Progress::new();
        let (tx, rx) = mpsc::channel::<Event>();

        // stops act in the callback itself: the loop sees them at its next
        // servo period, whatever the main loop is doing
        let stop_sub = |key: &str, emergency: bool| {
            let (stop, shared) = (stop.clone(), shared.clone());
            session
                .declare_subscriber(key)
                .callback(move |sample| {
                    let why = StopMessage::parse(&sample.payload().to_bytes())
                        .reason
                        .unwrap_or_else(|| {
                            if emergency {
                                "emergency stop key"
                            } else {
                                "stop key"
                            }
                            .into()
                        });
                    let mut sh = lock(&shared);
                    if matches!(sh.busy, Busy::Episode { .. }) {
                        if emergency {
                            stop.emergency(format!("{why} (zenoh)"));
                        } else {
                            stop.request(format!("{why} (zenoh)"));
                        }
                    }
                    if emergency {
                        sh.estop.get_or_insert(why.clone());
                        tracing::error!("serve: emergency stop: {why}");
                    } else {
                        tracing::warn!("serve: stop: {why}");
                    }
                })
                .wait()
                .map_err(|e| zerr("subscribe", key, e))
        };
        let _stop_sub = stop_sub(&keys.stop, false)?;
        let _estop_sub = stop_sub(&keys.estop, true)?;
        let sub = |key: &str, make: fn(Vec<u8>, Option<Query>) -> Event| {
            let tx = tx.clone();
            session
                .declare_subscriber(key)
                .callback(move |sample| {
                    let _ = tx.send(make(sample.payload().to_bytes().into_owned(), None));
                })
                .wait()
                .map_err(|e| zerr("subscribe", key, e))
        };
        let queryable = |key: &str, make: fn(Vec<u8>, Option<Query>) -> Event| {
            let tx = tx.clone();
            session
                .declare_queryable(key)
                .callback(move |q| {
                    let bytes = q
                        .payload()
                        .map(|p| p.to_bytes().into_owned())
                        .unwrap_or_default();
                    let _ = tx.send(make(bytes, Some(q)));
                })
                .wait()
                .map_err(|e| zerr("declare a queryable on", key, e))
        };
        let dock = |bytes, query| Event::Dock {
            bytes,
            query,
            at: Instant::now(),
        };
        let generate = |bytes, query| Event::Generate {
            bytes,
            query,
            at: Instant::now(),
        };
        let reset = |_bytes, query| Event::Reset { query };
        let _dock_sub = sub(&keys.dock, dock)?;
        let _dock_q = queryable(&keys.dock, dock)?;
        let _gen_sub = sub(&keys.generate, generate)?;
        let _gen_q = queryable(&keys.generate, generate)?;
        let _reset_sub = sub(&keys.reset, reset)?;
        let _reset_q = queryable(&keys.reset, reset)?;
        let health_points: Vec<serde_json::Value> = s
            .points
            .iter()
            .map(|sp| {
                let p = &points[&sp.id];
                serde_json::json!({
                    "id": p.id,
                    "task": p.plan.task.name,
                    "robot": p.plan.rig.name,
                    "camera": p.plan.camera,
                    "policy": p.plan.c.policy,
                    "load_ms": p.load_ms,
                    "warm_ms": p.warm_ms,
                    "map_from_dock": p.map_from_dock,
                    "tolerance": p.tolerance,
                    "max_ticks": p.plan.config.max_ticks,
                })
            })
            .collect();
        let _health_q = {
            let (shared, progress) = (shared.clone(), progress.clone());
            let site_shown = site_path.as_ref().map(|p| p.display().to_string());
            let (backend, robot, keys_json) = (
                s.backend.clone(),
                s.robot.clone(),
                serde_json::to_value(&keys)?,
            );
            session
                .declare_queryable(&keys.health)
                .callback(move |q| {
                    let sh = lock(&shared);
                    let mut pts = health_points.clone();
                    for p in &mut pts {
                        let kept = p["id"].as_str().and_then(|id| sh.kept.get(id)).copied();
                        p["model_kept"] = serde_json::json!(kept);
                    }
                    let h = serde_json::json!({
                        "version": PROTOCOL_VERSION,
                        "robot": robot,
                        "state": state_word(&sh),
                        "busy_request_id": busy_id(&sh.busy),
                        "tick": progress.ticks(),
                        "estop": sh.estop,
                        "uptime_s": started.elapsed().as_secs_f64(),
                        "site": site_shown,
                        "backend": backend,
                        "points": pts,
                        "keys": keys_json,
                        "recent_results": sh.recent,
                    });
                    drop(sh);
                    let key = q.key_expr().clone();
                    if let Err(e) = q.reply(key, json(&h)).wait() {
                        tracing::warn!("serve: health reply: {e}");
                    }
                })
                .wait()
                .map_err(|e| zerr("declare a queryable on", &keys.health, e))?
        };
        let token = session
            .liveliness()
            .declare_token(&keys.alive)
            .wait()
            .map_err(|e| zerr("declare the liveliness token", &keys.alive, e))?;

        // the status publisher
        let status_done = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let status_thread = {
            let (session, shared, progress, done) = (
                session.clone(),
                shared.clone(),
                progress.clone(),
                status_done.clone(),
            );
            let (key, robot, period) = (
                keys.status.clone(),
                s.robot.clone(),
                Duration::from_secs_f64(1.0 / s.status_hz),
            );
            std::thread::spawn(move || {
                let mut seq = 0u64;
                while !done.load(std::sync::atomic::Ordering::SeqCst) {
                    let st = {
                        let sh = lock(&shared);
                        status(&sh, &progress, &robot, seq, started)
                    };
                    if let Err(e) = session.put(&key, json(&st)).wait() {
                        tracing::warn!("serve: status: {e}");
                    }
                    seq += 1;
                    std::thread::sleep(period);
                }
            })
        };
        // the preview publisher: the newest policy cloud, a few times a second at most
        let preview_thread = (s.preview_hz > 0.0).then(|| {
            progress.enable_preview();
            let (session, shared, progress, done) = (
                session.clone(),
                shared.clone(),
                progress.clone(),
                status_done.clone(),
            );
            let cameras: HashMap<String, String> = points
                .values()
                .map(|p| (p.id.clone(), p.plan.camera.clone()))
                .collect();
            let (key, period) = (
                keys.preview.clone(),
                Duration::from_secs_f64(1.0 / s.preview_hz),
            );
            std::thread::spawn(move || {
                while !done.load(std::sync::atomic::Ordering::SeqCst) {
                    std::thread::sleep(period);
                    let (id, point) = match &lock(&shared).busy {
                        Busy::Episode {
                            request_id, point, ..
                        } => (request_id.clone(), point.clone()),
                        _ => continue,
                    };
                    let Some((tick, xyz)) = progress.take_preview() else {
                        continue;
                    };
                    let mut bytes = Vec::with_capacity(xyz.len() * 12);
                    for p in &xyz {
                        for v in [p.x, p.y, p.z] {
                            bytes.extend(v.to_le_bytes());
                        }
                    }
                    let header = serde_json::json!({
                        "version": PROTOCOL_VERSION,
                        "request_id": id,
                        "tick": tick,
                        "points": xyz.len(),
                        "camera": cameras.get(&point),
                        "frame": "camera",
                        "layout": "f32le_xyz",
                    });
                    if let Err(e) = session.put(&key, bytes).attachment(json(&header)).wait() {
                        tracing::warn!("serve: preview: {e}");
                    }
                }
            })
        });
        eprintln!(
            "serve: {} up: dock events on {}, status on {}, results on {} (Ctrl-C to stop)",
            s.robot, keys.dock, keys.status, keys.result
        );

        let mut seen: HashSet<String> = HashSet::new();
        let mut worker: Option<std::thread::JoinHandle<()>> = None;
        let out = loop {
            if r2rgen::interrupt::requested() {
                stop.request("interrupted (Ctrl-C or SIGTERM): the service is stopping");
                break Ok(());
            }
            let ev = match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(ev) => ev,
                Err(mpsc::RecvTimeoutError::Timeout) => continue,
                Err(mpsc::RecvTimeoutError::Disconnected) => break Ok(()),
            };
            match ev {
                Event::Done { result, point } => {
                    if let Some(h) = worker.take() {
                        let _ = h.join();
                    }
                    let mut sh = lock(&shared);
                    if let Some((id, policy)) = point
                        && let Some(p) = points.get_mut(&id)
                    {
                        if p.plan.model.is_some() {
                            sh.kept.insert(id, policy.is_some());
                        }
                        p.policy = policy;
                    }
                    sh.busy = Busy::Idle;
                    sh.recent.push_back(result.clone());
                    while sh.recent.len() > RECENT {
                        sh.recent.pop_front();
                    }
                    drop(sh);
                    eprintln!(
                        "serve: {} {}: {} ({}) in {:.1} s",
                        result.request,
                        result.request_id,
                        result.outcome,
                        result.reason,
                        result.duration_s
                    );
                    if let Err(e) = session.put(&keys.result, json(&result)).wait() {
                        tracing::warn!("serve: result: {e}");
                    }
                }
                Event::Reset { query } => {
                    let mut sh = lock(&shared);
                    let a = if matches!(sh.busy, Busy::Idle) {
                        let was = sh.estop.take();
                        Ack {
                            version: PROTOCOL_VERSION,
                            request_id: None,
                            request: "reset".into(),
                            accepted: true,
                            reason: was.map(|w| format!("cleared the emergency stop ({w})")),
                        }
                    } else {
                        refusal(
                            "reset",
                            None,
                            "an episode or generation is still ending".into(),
                        )
                    };
                    drop(sh);
                    ack(&session, &keys, query, &a);
                }
                Event::Dock { bytes, query, at } => {
                    let r = match DockRequest::parse(&bytes) {
                        Ok(r) => r,
                        Err(e) => {
                            let id = payload_text(&bytes).ok().and_then(|t| best_request_id(&t));
                            ack(&session, &keys, query, &refusal("dock", id, e.to_string()));
                            continue;
                        }
                    };
                    let refuse = |why: String| refusal("dock", Some(r.request_id.clone()), why);
                    let busy = lock(&shared).busy.clone();
                    let estop = lock(&shared).estop.clone();
                    let check = || -> Result<(), Ack> {
                        if let Some(w) = &estop {
                            return Err(refuse(format!(
                                "emergency stop latched ({w}): publish on {} to clear it",
                                keys.reset
                            )));
                        }
                        match &busy {
                            Busy::Idle => {}
                            Busy::Episode {
                                request_id, point, ..
                            } => {
                                return Err(refuse(format!(
                                    "busy: request {request_id} is running at point {point}"
                                )));
                            }
                            Busy::Generating { request_id, .. } => {
                                return Err(refuse(format!(
                                    "busy: generation request {request_id} is running"
                                )));
                            }
                        }
                        if seen.contains(&r.request_id) {
                            return Err(refuse(format!(
                                "request_id {} was already used in this run",
                                r.request_id
                            )));
                        }
                        let Some(p) = points.get(&r.point) else {
                            let mut known: Vec<&String> = points.keys().collect();
                            known.sort();
                            return Err(refuse(format!(
                                "point {}: not in the site (known: {known:?})",
                                r.point
                            )));
                        };
                        if let Some(d) = p.map_from_dock {
                            let Some(b) = r.map_from_base else {
                                return Err(refuse(format!(
                                    "map_from_base: missing: point {} checks where the base stopped",
                                    p.id
                                )));
                            };
                            if let Some(why) = outside_tolerance(dock_from_base(d, b), p.tolerance)
                            {
                                return Err(refuse(why));
                            }
                        }
                        if let Some(dir) = &s.log_dir
                            && dir.join(format!("{}.mcap", r.request_id)).exists()
                        {
                            return Err(refuse(format!(
                                "request_id {}: {} exists",
                                r.request_id,
                                dir.join(format!("{}.mcap", r.request_id)).display()
                            )));
                        }
                        Ok(())
                    };
                    if let Err(a) = check() {
                        ack(&session, &keys, query, &a);
                        continue;
                    }
                    seen.insert(r.request_id.clone());
                    let Some(p) = points.get_mut(&r.point) else {
                        continue;
                    };
                    let base = match (p.map_from_dock, r.map_from_base) {
                        (Some(d), Some(b)) => {
                            let o = dock_from_base(d, b);
                            Some(
                                p.world_from_dock
                                    * Isometry3::new(
                                        Vector3::new(o[0], o[1], 0.0),
                                        Vector3::new(0.0, 0.0, o[2]),
                                    ),
                            )
                        }
                        _ => None,
                    };
                    stop.clear();
                    progress.reset();
                    {
                        let mut sh = lock(&shared);
                        sh.busy = Busy::Episode {
                            request_id: r.request_id.clone(),
                            point: p.id.clone(),
                            at,
                            max_ticks: p.plan.config.max_ticks,
                        };
                        if p.plan.model.is_some() {
                            sh.kept.insert(p.id.clone(), false);
                        }
                    }
                    ack(
                        &session,
                        &keys,
                        query,
                        &Ack {
                            version: PROTOCOL_VERSION,
                            request_id: Some(r.request_id.clone()),
                            request: "dock".into(),
                            accepted: true,
                            reason: None,
                        },
                    );
                    let job = EpisodeJob {
                        plan: p.plan.clone(),
                        policy: p.policy.take(),
                        point: p.id.clone(),
                        request: r,
                        base,
                        at,
                        stop: stop.clone(),
                        progress: progress.clone(),
                        log: s.log_dir.clone(),
                    };
                    let tx = tx.clone();
                    worker = Some(std::thread::spawn(move || {
                        let _ = tx.send(job.run());
                    }));
                }
                Event::Generate { bytes, query, at } => {
                    let r = match GenerateRequest::parse(&bytes) {
                        Ok(r) => r,
                        Err(e) => {
                            let id = payload_text(&bytes).ok().and_then(|t| best_request_id(&t));
                            ack(
                                &session,
                                &keys,
                                query,
                                &refusal("generate", id, e.to_string()),
                            );
                            continue;
                        }
                    };
                    // paths a stranger sends are confined to the site's
                    // generate_dirs (no dataset written as this user anywhere)
                    let confined = s
                        .confine("bundle", &r.bundle)
                        .and_then(|_| s.confine("out", &r.out));
                    let why = {
                        let sh = lock(&shared);
                        let busy = match &sh.busy {
                            Busy::Idle if seen.contains(&r.request_id) => Some(format!(
                                "request_id {} was already used in this run",
                                r.request_id
                            )),
                            Busy::Idle => None,
                            Busy::Episode { request_id, .. } => Some(format!(
                                "busy: episode {request_id} is running (generation waits for the robot to be idle)"
                            )),
                            Busy::Generating { request_id, .. } => {
                                Some(format!("busy: generation request {request_id} is running"))
                            }
                        };
                        busy.or_else(|| confined.err())
                    };
                    if let Some(why) = why {
                        ack(
                            &session,
                            &keys,
                            query,
                            &refusal("generate", Some(r.request_id.clone()), why),
                        );
                        continue;
                    }
                    seen.insert(r.request_id.clone());
                    let demos = Arc::new(Mutex::new(None));
                    lock(&shared).busy = Busy::Generating {
                        request_id: r.request_id.clone(),
                        at,
                        demos: demos.clone(),
                    };
                    ack(
                        &session,
                        &keys,
                        query,
                        &Ack {
                            version: PROTOCOL_VERSION,
                            request_id: Some(r.request_id.clone()),
                            request: "generate".into(),
                            accepted: true,
                            reason: None,
                        },
                    );
                    let tx = tx.clone();
                    worker = Some(std::thread::spawn(move || {
                        let _ = tx.send(generate_job(&r, at, &demos));
                    }));
                }
            }
        };
        // an episode still running ends under control (stopped above), then the service
        if let Some(h) = worker.take() {
            let _ = h.join();
            while let Ok(ev) = rx.try_recv() {
                if let Event::Done { result, .. } = ev {
                    let _ = session.put(&keys.result, json(&result)).wait();
                }
            }
        }
        status_done.store(true, std::sync::atomic::Ordering::SeqCst);
        let _ = status_thread.join();
        if let Some(t) = preview_thread {
            let _ = t.join();
        }
        drop(token);
        if let Err(e) = session.close().wait() {
            tracing::warn!("serve: closing the session: {e}");
        }
        // Ctrl-C or SIGTERM is how a service is stopped (systemd, a
        // launcher): a clean stop exits 0
        eprintln!("serve: stopped");
        out
    }

    fn busy_id(b: &Busy) -> Option<&str> {
        match b {
            Busy::Idle => None,
            Busy::Episode { request_id, .. } | Busy::Generating { request_id, .. } => {
                Some(request_id)
            }
        }
    }

    fn state_word(sh: &Shared) -> &'static str {
        match (&sh.busy, &sh.estop) {
            (Busy::Episode { .. }, _) => "running",
            (Busy::Generating { .. }, _) => "generating",
            (Busy::Idle, Some(_)) => "estopped",
            (Busy::Idle, None) => "idle",
        }
    }

    fn status(sh: &Shared, progress: &Progress, robot: &str, seq: u64, started: Instant) -> Status {
        let (point, at, max_ticks, episode) = match &sh.busy {
            Busy::Episode {
                point,
                at,
                max_ticks,
                ..
            } => (Some(point.clone()), Some(*at), *max_ticks, true),
            Busy::Generating { at, .. } => (None, Some(*at), 0, false),
            Busy::Idle => (None, None, 0, false),
        };
        let since = |f: Option<Instant>| {
            f.zip(at)
                .filter(|_| episode)
                .map(|(f, a)| f.saturating_duration_since(a).as_secs_f64() * 1e3)
        };
        let first = since(progress.first_command_at());
        let first_policy = since(progress.first_chunk_command_at());
        Status {
            version: PROTOCOL_VERSION,
            seq,
            robot: robot.into(),
            state: state_word(sh).into(),
            request_id: busy_id(&sh.busy).map(str::to_string),
            point,
            loop_state: episode.then(|| {
                serde_json::to_value(progress.state())
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default()
            }),
            tick: if episode { progress.ticks() } else { 0 },
            max_ticks,
            commands: if episode { progress.commands() } else { 0 },
            elapsed_s: at.map_or(0.0, |a| a.elapsed().as_secs_f64()),
            request_to_first_command_ms: first,
            request_to_first_policy_command_ms: first_policy,
            uptime_s: started.elapsed().as_secs_f64(),
            demos: match &sh.busy {
                Busy::Generating { demos, .. } => *demos.lock().unwrap_or_else(|p| p.into_inner()),
                _ => None,
            },
        }
    }

    /// An accepted dock request, run on its own thread.
    struct EpisodeJob {
        plan: Arc<Plan>,
        policy: Option<Box<dyn ChunkPolicy>>,
        point: String,
        request: DockRequest,
        base: Option<Isometry3<f64>>,
        at: Instant,
        stop: StopHandle,
        progress: Progress,
        log: Option<PathBuf>,
    }

    impl EpisodeJob {
        fn run(mut self) -> Event {
            let layout = match self.plan.task.sample_layout(self.request.seed.unwrap_or(0)) {
                Ok(l) => l,
                Err(e) => return self.error(format!("layout: {e}")),
            };
            let log = self
                .log
                .as_ref()
                .map(|d| d.join(format!("{}.mcap", self.request.request_id)));
            let plan = self.plan.clone();
            let mut kept = self.policy.take();
            let stop = self.stop.clone();
            let ran = {
                let run = EpisodeRun {
                    e: 0,
                    seed: Some(self.request.seed.unwrap_or(0)),
                    layout,
                    base: self.base,
                    stop: &stop,
                    log,
                    verbose: false,
                    policy: kept.as_mut().map(|b| b.as_mut() as &mut dyn ChunkPolicy),
                    progress: Some(self.progress.clone()),
                };
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    deploy::one_episode(&plan, run)
                }))
            };
            self.policy = kept;
            let ep = match ran {
                Ok(Ok(ep)) => ep,
                Ok(Err(e)) => return self.error(format!("{e:#}")),
                Err(_) => {
                    // the model may be in any state after a panic: it is dropped
                    // and loaded again by the next episode
                    self.policy = None;
                    return self.error("internal error: the episode panicked".into());
                }
            };
            let reason = ep
                .outcome
                .transitions
                .last()
                .map(|t| t.reason.clone())
                .unwrap_or_default();
            let since = |f: Option<Instant>| {
                f.map(|f| f.saturating_duration_since(self.at).as_secs_f64() * 1e3)
            };
            let first = since(self.progress.first_command_at());
            let first_policy = since(self.progress.first_chunk_command_at());
            Event::Done {
                result: ResultMessage {
                    version: PROTOCOL_VERSION,
                    request_id: self.request.request_id.clone(),
                    request: "dock".into(),
                    point: Some(self.point.clone()),
                    outcome: outcome_of(ep.outcome.state, ep.success, &reason).into(),
                    reason,
                    duration_s: self.at.elapsed().as_secs_f64(),
                    ticks: ep.outcome.ticks,
                    request_to_first_command_ms: first,
                    request_to_first_policy_command_ms: first_policy,
                    path: ep.log,
                },
                point: Some((self.point, self.policy)),
            }
        }

        fn error(self, reason: String) -> Event {
            Event::Done {
                result: ResultMessage {
                    version: PROTOCOL_VERSION,
                    request_id: self.request.request_id.clone(),
                    request: "dock".into(),
                    point: Some(self.point.clone()),
                    outcome: "error".into(),
                    reason,
                    duration_s: self.at.elapsed().as_secs_f64(),
                    ticks: self.progress.ticks(),
                    request_to_first_command_ms: None,
                    request_to_first_policy_command_ms: None,
                    path: None,
                },
                point: Some((self.point, self.policy)),
            }
        }
    }

    /// Runs an accepted generation request as `r2rgen generate --source
    /// BUNDLE --out OUT [--layouts N] [--seed S]` would.
    fn generate_job(r: &GenerateRequest, at: Instant, demos: &Mutex<Option<[usize; 2]>>) -> Event {
        #[derive(clap::Parser)]
        struct Wrap {
            #[command(flatten)]
            g: super::super::generate::GenerateArgs,
        }
        use clap::Parser;
        let mut argv = vec![
            "generate".to_string(),
            "--source".into(),
            r.bundle.display().to_string(),
            "--out".into(),
            r.out.display().to_string(),
        ];
        if let Some(n) = r.layouts {
            argv.extend(["--layouts".into(), n.to_string()]);
        }
        if let Some(s) = r.seed {
            argv.extend(["--seed".into(), s.to_string()]);
        }
        let done = |outcome: &str, reason: String, path: Option<PathBuf>| Event::Done {
            result: ResultMessage {
                version: PROTOCOL_VERSION,
                request_id: r.request_id.clone(),
                request: "generate".into(),
                point: None,
                outcome: outcome.into(),
                reason,
                duration_s: at.elapsed().as_secs_f64(),
                ticks: 0,
                request_to_first_command_ms: None,
                request_to_first_policy_command_ms: None,
                path,
            },
            point: None,
        };
        let args = match Wrap::try_parse_from(&argv) {
            Ok(w) => w.g,
            Err(e) => return done("error", e.to_string(), None),
        };
        let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            super::super::generate::generate_with(&args, &mut |done, total| {
                *demos.lock().unwrap_or_else(|p| p.into_inner()) = Some([done, total]);
            })
        }));
        match ran {
            Ok(Ok(())) => done("success", "dataset written".into(), Some(r.out.clone())),
            Ok(Err(e)) => done("error", format!("{e:#}"), None),
            Err(_) => done("error", "internal error: generation panicked".into(), None),
        }
    }
}
