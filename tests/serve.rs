//! The docking-point service (`r2rgen serve`, feature `zenoh`): the real
//! binary in a child process with its own zenoh session listening on
//! 127.0.0.1, the test's client session connected to it, multicast
//! scouting off on both. Dock events run sim episodes with the expert;
//! status, acks and results are read as a client reads them; refusals,
//! malformed payloads, stops, emergency stops, a client that goes away,
//! the liveliness token, site errors, a ROS 2 CDR payload, the Python
//! `eclipse-zenoh` client (`tools/zenoh_dock_client.py`).
#![cfg(feature = "zenoh")]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use zenoh::Wait;

const BIN: &str = env!("CARGO_BIN_EXE_r2rgen");

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A deploy config on the wall clock (real time: an episode lasts
/// `max_ticks / 5` seconds), for the tests that act mid-episode.
fn wall_deploy(dir: &Path, max_ticks: usize) -> PathBuf {
    let p = dir.join("wall.toml");
    std::fs::write(
        &p,
        format!("clock = \"wall\"\n[loop]\nmax_ticks = {max_ticks}\n"),
    )
    .unwrap();
    p
}

/// A site with point `fast` (virtual clock, place_bottle, the expert,
/// docked at the map origin) and point `slow` (wall clock, `slow_ticks`
/// ticks), logs under the site's directory.
fn site_text(dir: &Path, slow_ticks: usize) -> String {
    let wall = wall_deploy(dir, slow_ticks);
    format!(
        r#"version = 1
robot = "bot"
prefix = "test"
log_dir = "logs"
generate_dirs = ["."]
status_hz = 10.0
preview_hz = 5.0
[zenoh]
listen = []
[[point]]
id = "fast"
task = "place_bottle"
policy = "expert"
map_from_dock = [1.0, 2.0, 0.5]
tolerance = [0.05, 0.10, 0.15]
[[point]]
id = "slow"
task = "place_bottle"
policy = "expert"
deploy = "{}"
"#,
        wall.display()
    )
}

/// The service in a child process.
struct Service {
    child: Child,
    port: u16,
    dir: tempfile::TempDir,
}

impl Service {
    fn start(slow_ticks: usize) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let site = dir.path().join("site.toml");
        std::fs::write(&site, site_text(dir.path(), slow_ticks)).unwrap();
        Self::start_with(dir, &site, &[])
    }

    fn start_with(dir: tempfile::TempDir, site: &Path, extra: &[&str]) -> Self {
        let port = free_port();
        let child = Command::new(BIN)
            .arg("serve")
            .arg("--site")
            .arg(site)
            .arg("--listen")
            .arg(format!("tcp/127.0.0.1:{port}"))
            .args(extra)
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(dir.path().join("serve.log")).unwrap())
            .spawn()
            .unwrap();
        Self { child, port, dir }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("serve.log")).unwrap_or_default()
    }

    /// SIGTERM, as systemd or a launcher stops it; its exit status.
    fn terminate(&mut self) -> std::process::ExitStatus {
        unsafe {
            libc::kill(self.child.id() as i32, libc::SIGTERM);
        }
        let t = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return s;
            }
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "serve did not exit on SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The test's side: a zenoh session connected to the service, subscribed
/// to its status, acks and results.
struct Client {
    session: zenoh::Session,
    status: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    ack: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    result: zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    base: String,
}

fn client_session(port: u16) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#).unwrap();
    c.insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .unwrap();
    c.insert_json5("listen/endpoints", "[]").unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    zenoh::open(c).wait().unwrap()
}

fn alive_tokens(session: &zenoh::Session, base: &str) -> usize {
    session
        .liveliness()
        .get(format!("{base}/alive"))
        .timeout(Duration::from_secs(1))
        .wait()
        .unwrap()
        .iter()
        .filter(|r| r.result().is_ok())
        .count()
}

impl Client {
    /// Connects to `svc` and waits (up to 60 s: the service loads first)
    /// for its liveliness token.
    fn connect(svc: &Service) -> Self {
        let base = "test/bot".to_string();
        let t = Instant::now();
        let session = loop {
            let s = client_session(svc.port);
            if alive_tokens(&s, &base) == 1 {
                break s;
            }
            let _ = s.close().wait();
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "no liveliness token on {base}/alive; serve's log:\n{}",
                svc.log()
            );
            std::thread::sleep(Duration::from_millis(200));
        };
        let sub = |k: &str| {
            session
                .declare_subscriber(format!("{base}/{k}"))
                .wait()
                .unwrap()
        };
        Self {
            status: sub("status"),
            ack: sub("ack"),
            result: sub("result"),
            session,
            base,
        }
    }

    fn put(&self, key: &str, payload: Vec<u8>) {
        self.session
            .put(format!("{}/{key}", self.base), payload)
            .wait()
            .unwrap();
    }

    fn dock(&self, id: &str, point: &str, map_from_base: Option<[f64; 3]>) {
        let mut r = json!({"version": 1, "request_id": id, "point": point});
        if let Some(b) = map_from_base {
            r["map_from_base"] = json!(b);
        }
        self.put("dock", r.to_string().into_bytes());
    }

    /// The next message on `sub` whose `request_id` is `id` (or any, for `None`).
    fn next(
        sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
        id: Option<&str>,
        within: Duration,
    ) -> Value {
        let t = Instant::now();
        while let Some(left) = within.checked_sub(t.elapsed()) {
            if let Ok(Some(s)) = sub.recv_timeout(left) {
                let v: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
                assert_eq!(v["version"], 1, "{v}");
                if id.is_none_or(|id| v["request_id"] == id) {
                    return v;
                }
            }
        }
        panic!("nothing for {id:?} within {within:?}");
    }

    fn ack_of(&self, id: Option<&str>) -> Value {
        Self::next(&self.ack, id, Duration::from_secs(30))
    }

    fn result_of(&self, id: &str, within: Duration) -> Value {
        Self::next(&self.result, Some(id), within)
    }

    fn health(&self) -> Value {
        let replies = self
            .session
            .get(format!("{}/health", self.base))
            .timeout(Duration::from_secs(10))
            .wait()
            .unwrap();
        let r = replies.recv().expect("a health reply");
        let s = r.into_result().expect("an ok reply");
        serde_json::from_slice(&s.payload().to_bytes()).unwrap()
    }

    /// Status messages until `f` holds for one (returned), within `within`.
    fn status_until(&self, within: Duration, f: impl Fn(&Value) -> bool) -> Value {
        let t = Instant::now();
        loop {
            let v = Self::next(&self.status, None, within.saturating_sub(t.elapsed()));
            if f(&v) {
                return v;
            }
        }
    }
}

#[test]
fn a_dock_event_runs_the_points_task_with_status_in_order_and_a_result() {
    let svc = Service::start(40);
    let c = Client::connect(&svc);
    // the base stopped 2 cm off the point along the dock's x (inside ±5 cm)
    let (x, y, yaw) = (1.0 + 0.02 * 0.5f64.cos(), 2.0 + 0.02 * 0.5f64.sin(), 0.5);
    c.dock("d1", "fast", Some([x, y, yaw]));
    let ack = c.ack_of(Some("d1"));
    assert_eq!(ack["accepted"], true, "{ack}");
    assert_eq!(ack["request"], "dock");
    let result = c.result_of("d1", Duration::from_secs(120));
    assert_eq!(result["outcome"], "success", "{result}\n{}", svc.log());
    assert_eq!(result["point"], "fast");
    assert!(result["ticks"].as_u64().unwrap() > 10, "{result}");
    let first = result["request_to_first_command_ms"].as_f64().unwrap();
    let first_policy = result["request_to_first_policy_command_ms"]
        .as_f64()
        .unwrap();
    assert!(first > 0.0 && first_policy > first, "{result}");
    // the log is where the result says, named by the request
    let log = PathBuf::from(result["path"].as_str().unwrap());
    assert_eq!(log, svc.dir.path().join("logs/d1.mcap"));
    assert!(std::fs::metadata(&log).unwrap().len() > 1000);
    // status messages in order: seq strictly rising, the episode's tick
    // never going back, and it ends idle
    let mut statuses = Vec::new();
    while let Ok(Some(s)) = c.status.try_recv() {
        statuses.push(serde_json::from_slice::<Value>(&s.payload().to_bytes()).unwrap());
    }
    let idle = c.status_until(Duration::from_secs(10), |v| v["state"] == "idle");
    statuses.push(idle);
    assert!(statuses.len() >= 2);
    for w in statuses.windows(2) {
        assert!(
            w[1]["seq"].as_u64() > w[0]["seq"].as_u64(),
            "{} then {}",
            w[0],
            w[1]
        );
    }
    let running: Vec<&Value> = statuses
        .iter()
        .filter(|s| s["request_id"] == "d1")
        .collect();
    for w in running.windows(2) {
        assert!(w[1]["tick"].as_u64() >= w[0]["tick"].as_u64());
    }
    // health lists the result for a client that was not listening
    let h = c.health();
    assert_eq!(h["state"], "idle");
    assert_eq!(h["recent_results"][0]["request_id"], "d1");
    assert_eq!(h["points"].as_array().unwrap().len(), 2);
    // a second episode's status starts from its own tick 0: never the
    // last episode's figures
    while c.status.try_recv().ok().flatten().is_some() {}
    c.dock("d2", "fast", Some([x, y, yaw]));
    assert_eq!(c.ack_of(Some("d2"))["accepted"], true);
    // right after the ack (the sim is still being set up) health shows d2
    // at its start, not d1's last tick
    let h = c.health();
    if h["busy_request_id"] == "d2" {
        let d1_ticks = result["ticks"].as_u64().unwrap();
        assert!(h["tick"].as_u64().unwrap() < d1_ticks / 2, "{h}");
    }
    let r2 = c.result_of("d2", Duration::from_secs(120));
    assert_eq!(r2["outcome"], "success");
    let mut d2 = Vec::new();
    while let Ok(Some(s)) = c.status.try_recv() {
        let v: Value = serde_json::from_slice(&s.payload().to_bytes()).unwrap();
        if v["request_id"] == "d2" {
            d2.push(v);
        }
    }
    for w in d2.windows(2) {
        assert!(
            w[1]["tick"].as_u64() >= w[0]["tick"].as_u64(),
            "{} then {}",
            w[0],
            w[1]
        );
    }
    if let Some(first) = d2.first() {
        assert!(first["tick"].as_u64() < r2["ticks"].as_u64(), "{first}");
    }
    // the same request id again is refused (a re-sent event runs once)
    c.dock("d1", "fast", Some([x, y, yaw]));
    let again = c.ack_of(Some("d1"));
    assert_eq!(again["accepted"], false);
    assert!(again["reason"].as_str().unwrap().contains("already used"));
}

#[test]
fn refusals_and_malformed_payloads_get_replies_and_the_service_keeps_serving() {
    let svc = Service::start(40);
    let c = Client::connect(&svc);
    // malformed: not JSON, the wrong version, an unknown field, a bad id
    c.put("dock", b"dock at fast please".to_vec());
    let a = c.ack_of(None);
    assert_eq!(
        (a["accepted"].clone(), a["request_id"].clone()),
        (json!(false), Value::Null)
    );
    assert!(
        a["reason"]
            .as_str()
            .unwrap()
            .starts_with("malformed payload"),
        "{a}"
    );
    c.put(
        "dock",
        br#"{"version":2,"request_id":"v2","point":"fast"}"#.to_vec(),
    );
    let a = c.ack_of(Some("v2"));
    assert!(a["reason"].as_str().unwrap().contains("version 2"), "{a}");
    c.put(
        "dock",
        br#"{"version":1,"request_id":"u","point":"fast","speed":9}"#.to_vec(),
    );
    assert_eq!(c.ack_of(Some("u"))["accepted"], false);
    c.put("dock", vec![0xff, 0xfe, 0x00]);
    assert_eq!(c.ack_of(None)["accepted"], false);
    // an unknown point names the known ones
    c.dock("p", "kitchen", None);
    let a = c.ack_of(Some("p"));
    assert!(a["reason"].as_str().unwrap().contains("kitchen"), "{a}");
    assert!(a["reason"].as_str().unwrap().contains("fast"), "{a}");
    // the base off the point by more than the tolerance (6 cm in x), or
    // not reported where the point checks it
    c.dock(
        "off",
        "fast",
        Some([1.0 + 0.06 * 0.5f64.cos(), 2.0 + 0.06 * 0.5f64.sin(), 0.5]),
    );
    let a = c.ack_of(Some("off"));
    assert!(
        a["reason"]
            .as_str()
            .unwrap()
            .contains("off the docking point in x"),
        "{a}"
    );
    c.dock("nopose", "fast", None);
    assert!(
        c.ack_of(Some("nopose"))["reason"]
            .as_str()
            .unwrap()
            .contains("map_from_base")
    );
    // busy: a second dock while the slow one runs
    c.dock("s1", "slow", None);
    assert_eq!(c.ack_of(Some("s1"))["accepted"], true);
    c.status_until(Duration::from_secs(30), |v| {
        v["request_id"] == "s1" && v["tick"].as_u64() > Some(0)
    });
    c.dock("s2", "fast", Some([1.0, 2.0, 0.5]));
    let a = c.ack_of(Some("s2"));
    assert_eq!(a["accepted"], false);
    assert!(
        a["reason"].as_str().unwrap().contains("busy: request s1"),
        "{a}"
    );
    // generation is refused while an episode runs
    c.put(
        "generate",
        json!({"version":1,"request_id":"g1","bundle":"/nowhere","out":"/tmp/x.zarr"})
            .to_string()
            .into_bytes(),
    );
    let a = c.ack_of(Some("g1"));
    assert!(
        a["reason"].as_str().unwrap().contains("generation waits"),
        "{a}"
    );
    // the query form of a dock: the ack is the reply
    let replies = c
        .session
        .get(format!("{}/dock", c.base))
        .payload(json!({"version":1,"request_id":"q1","point":"fast"}).to_string())
        .timeout(Duration::from_secs(10))
        .wait()
        .unwrap();
    let reply: Value = serde_json::from_slice(
        &replies
            .recv()
            .unwrap()
            .into_result()
            .unwrap()
            .payload()
            .to_bytes(),
    )
    .unwrap();
    assert_eq!(reply["request_id"], "q1");
    assert_eq!(reply["accepted"], false);
    // still serving: the slow episode ends with its result, health answers
    let r = c.result_of("s1", Duration::from_secs(60));
    assert_eq!(
        r["outcome"], "failed",
        "40 ticks are too few to place the bottle: {r}"
    );
    assert_eq!(c.health()["state"], "idle");
}

#[test]
fn a_stop_ends_the_episode_within_a_cycle_and_the_result_says_why() {
    let svc = Service::start(300);
    let c = Client::connect(&svc);
    let preview = c
        .session
        .declare_subscriber(format!("{}/preview", c.base))
        .wait()
        .unwrap();
    c.dock("s", "slow", None);
    assert_eq!(c.ack_of(Some("s"))["accepted"], true);
    c.status_until(Duration::from_secs(30), |v| {
        v["request_id"] == "s" && v["tick"].as_u64() >= Some(5)
    });
    // the preview: the policy's 4096 points in the camera's optical frame
    // (in front of it: z > 0), as its attachment describes
    let sample = preview
        .recv_timeout(Duration::from_secs(10))
        .unwrap()
        .expect("a preview cloud");
    let header: Value =
        serde_json::from_slice(&sample.attachment().expect("a header").to_bytes()).unwrap();
    assert_eq!(header["version"], 1);
    assert_eq!(header["request_id"], "s");
    assert_eq!(
        (header["frame"].clone(), header["layout"].clone()),
        (json!("camera"), json!("f32le_xyz"))
    );
    assert_eq!(header["camera"], "exterior");
    let bytes = sample.payload().to_bytes();
    let n = header["points"].as_u64().unwrap() as usize;
    assert_eq!(n, 4096);
    assert_eq!(bytes.len(), 12 * n);
    let f: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert!(f.iter().all(|v| v.is_finite()));
    assert!(
        f.chunks_exact(3).all(|p| p[2] > 0.1 && p[2] < 3.0),
        "depths in the camera's range"
    );
    let at = c.health()["tick"].as_u64().unwrap();
    c.put("stop", br#"{"reason":"operator"}"#.to_vec());
    let r = c.result_of("s", Duration::from_secs(10));
    assert_eq!(r["outcome"], "stopped", "{r}");
    assert!(r["reason"].as_str().unwrap().contains("operator"), "{r}");
    // at 5 Hz a tick is 200 ms: the stop acted within the tick it arrived
    // in or the next (health's tick was read before the stop was sent)
    let ticks = r["ticks"].as_u64().unwrap();
    assert!(
        ticks <= at + 2,
        "stopped at tick {ticks}, the stop was sent at {at}"
    );
    // a stop while idle stops nothing that comes after
    c.put("stop", Vec::new());
    std::thread::sleep(Duration::from_millis(300));
    c.dock("f", "fast", Some([1.0, 2.0, 0.5]));
    assert_eq!(
        c.result_of("f", Duration::from_secs(120))["outcome"],
        "success"
    );
}

#[test]
fn an_emergency_stop_latches_until_reset() {
    let svc = Service::start(300);
    let c = Client::connect(&svc);
    c.dock("e", "slow", None);
    assert_eq!(c.ack_of(Some("e"))["accepted"], true);
    c.status_until(Duration::from_secs(30), |v| v["tick"].as_u64() >= Some(3));
    // an unreadable payload still stops
    c.put("estop", vec![0xde, 0xad]);
    let r = c.result_of("e", Duration::from_secs(10));
    assert_eq!(r["outcome"], "stopped");
    assert!(
        r["reason"].as_str().unwrap().starts_with("emergency stop"),
        "{r}"
    );
    c.status_until(Duration::from_secs(5), |v| v["state"] == "estopped");
    c.dock("e2", "fast", Some([1.0, 2.0, 0.5]));
    let a = c.ack_of(Some("e2"));
    assert!(a["reason"].as_str().unwrap().contains("latched"), "{a}");
    c.put("reset", Vec::new());
    let a = c.ack_of(None);
    assert_eq!(
        (a["request"].clone(), a["accepted"].clone()),
        (json!("reset"), json!(true))
    );
    c.dock("e3", "fast", Some([1.0, 2.0, 0.5]));
    assert_eq!(
        c.result_of("e3", Duration::from_secs(120))["outcome"],
        "success"
    );
}

#[test]
fn a_client_going_away_does_not_stop_the_episode_and_the_token_goes_with_the_service() {
    let mut svc = Service::start(25);
    {
        let c = Client::connect(&svc);
        c.dock("k", "slow", None);
        assert_eq!(c.ack_of(Some("k"))["accepted"], true);
        c.status_until(Duration::from_secs(30), |v| v["tick"].as_u64() >= Some(2));
        c.session.close().wait().unwrap();
    }
    // another client, later, finds the episode's result in health
    std::thread::sleep(Duration::from_secs(6));
    let c = Client::connect(&svc);
    let t = Instant::now();
    let r = loop {
        let h = c.health();
        if let Some(r) = h["recent_results"]
            .as_array()
            .and_then(|a| a.iter().find(|r| r["request_id"] == "k"))
        {
            break r.clone();
        }
        assert!(t.elapsed() < Duration::from_secs(60), "{h}");
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(r["ticks"], 25, "ran to its end: {r}");
    assert_eq!(r["outcome"], "failed");
    // the token is there while the service runs, gone once it exits
    assert_eq!(alive_tokens(&c.session, &c.base), 1);
    let status = svc.terminate();
    assert!(
        status.success(),
        "SIGTERM is a clean stop: {status:?}\n{}",
        svc.log()
    );
    let t = Instant::now();
    while alive_tokens(&c.session, &c.base) != 0 {
        assert!(t.elapsed() < Duration::from_secs(15), "the token stayed");
    }
}

#[test]
fn a_ros2_string_payload_docks() {
    let svc = Service::start(40);
    let c = Client::connect(&svc);
    // std_msgs/msg/String in CDR little-endian, as zenoh-bridge-ros2dds
    // forwards a ROS 2 publication: the encapsulation header, the uint32
    // length counting the NUL, the bytes, the NUL
    let text = json!({"version":1,"request_id":"ros","point":"fast","map_from_base":[1.0,2.0,0.5]})
        .to_string();
    let mut cdr = vec![0u8, 1, 0, 0];
    cdr.extend(((text.len() + 1) as u32).to_le_bytes());
    cdr.extend(text.as_bytes());
    cdr.push(0);
    c.put("dock", cdr.clone());
    assert_eq!(c.ack_of(Some("ros"))["accepted"], true);
    assert_eq!(
        c.result_of("ros", Duration::from_secs(120))["outcome"],
        "success"
    );
    // a truncated one is malformed, and named so
    c.put("dock", cdr[..cdr.len() - 3].to_vec());
    let a = c.ack_of(None);
    assert!(a["reason"].as_str().unwrap().contains("CDR"), "{a}");
}

#[test]
fn site_errors_name_the_file_and_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&str, &str); 5] = [
        ("version = 1\n", "point"),
        (
            "version = 1\n[[point]]\nid = \"a\"\ntask = \"no_such_task\"\n",
            "point[0] (a)",
        ),
        (
            "version = 1\n[zenoh]\nlisten = [\"udp/0.0.0.0:1\"]\n[[point]]\nid = \"a\"\ntask = \"place_bottle\"\n",
            "zenoh.listen",
        ),
        (
            "version = 1\n[[point]]\nid = \"a\"\ntask = \"place_bottle\"\npolicy = \"models/none\"\n",
            "point[0] (a)",
        ),
        (
            "version = 1\n[[point]]\nid = \"a\"\ntask = \"place_bottle\"\ndeploy = \"missing.toml\"\n",
            "missing.toml",
        ),
    ];
    for (i, (text, field)) in cases.iter().enumerate() {
        let site = dir.path().join(format!("site{i}.toml"));
        std::fs::write(&site, text).unwrap();
        let out = Command::new(BIN)
            .args(["serve", "--site"])
            .arg(&site)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{text}: {err}");
        assert!(err.contains(&format!("site{i}.toml")), "{err}");
        assert!(err.contains(field), "{field} in {err}");
    }
    let out = Command::new(BIN)
        .args(["serve", "--site", "/no/such/site.toml"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/no/such/site.toml"));
}

#[test]
fn a_model_point_is_loaded_once_and_kept() {
    let dir = tempfile::tempdir().unwrap();
    let model = concat!(env!("CARGO_MANIFEST_DIR"), "/models/tiny_ur5e");
    let site = dir.path().join("site.toml");
    std::fs::write(
        &site,
        format!(
            "version = 1\nrobot = \"bot\"\nprefix = \"test\"\n[[point]]\nid = \"m\"\ntask = \"place_bottle\"\npolicy = \"{model}\"\ndeploy = \"{}\"\n",
            wall_deploy(dir.path(), 4).display()
        ),
    )
    .unwrap();
    let svc = Service::start_with(dir, &site, &[]);
    let t = Instant::now();
    while !svc.log().contains("serve: bot up") {
        if svc.log().contains("onnxruntime")
            && std::env::var("R2RGEN_REQUIRE_ORT").as_deref() != Ok("1")
        {
            eprintln!("SKIPPED: onnxruntime is not installed here:\n{}", svc.log());
            return;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "{}", svc.log());
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        svc.log().contains("point m: model loaded in"),
        "{}",
        svc.log()
    );
    let c = Client::connect(&svc);
    let h = c.health();
    assert_eq!(h["points"][0]["model_kept"], true, "{h}");
    assert!(h["points"][0]["warm_ms"].as_f64().unwrap() > 0.0);
    for id in ["m1", "m2"] {
        c.dock(id, "m", None);
        assert_eq!(c.ack_of(Some(id))["accepted"], true);
        let r = c.result_of(id, Duration::from_secs(60));
        // the tiny model is random: the episode ends somehow, but it runs
        assert_ne!(r["outcome"], "error", "{r}");
        assert!(r["ticks"].as_u64().unwrap() >= 1, "{r}");
        assert_eq!(c.health()["points"][0]["model_kept"], true);
    }
    // loaded once: one line at start, none per episode
    assert_eq!(
        svc.log().matches("model loaded").count(),
        1,
        "{}",
        svc.log()
    );
}

#[test]
fn the_python_eclipse_zenoh_client_docks() {
    let Some(py) = std::env::var_os("R2RGEN_ZENOH_PYTHON") else {
        let msg = "SKIPPED: set R2RGEN_ZENOH_PYTHON to a Python with eclipse-zenoh 1.10 (CI does)";
        if std::env::var_os("R2RGEN_REQUIRE_ZENOH_PYTHON").is_some() {
            panic!("{msg}, and R2RGEN_REQUIRE_ZENOH_PYTHON is set");
        }
        eprintln!("{msg}");
        return;
    };
    let svc = Service::start(40);
    let _c = Client::connect(&svc);
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/zenoh_dock_client.py");
    // the last two runs take the default request id: each run a new one
    // (a fixed default was refused as a repeat on the second run)
    for (id, ros2) in [(Some("py1"), false), (None, true), (None, false)] {
        let mut cmd = Command::new(&py);
        cmd.arg(script)
            .args(["--connect", &format!("tcp/127.0.0.1:{}", svc.port)])
            .args(["--prefix", "test", "--robot", "bot", "--point", "fast"])
            .args(["--map-from-base", "1.0", "2.0", "0.5"])
            .args(["--timeout", "120"]);
        if let Some(id) = id {
            cmd.args(["--request-id", id]);
        }
        if ros2 {
            cmd.arg("--ros2");
        }
        let out = cmd.output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{stdout}\n{}\nserve:\n{}",
            String::from_utf8_lossy(&out.stderr),
            svc.log()
        );
        // the result line (a status delivered on another thread may race it)
        let result = stdout
            .lines()
            .filter_map(|l| serde_json::from_str::<Value>(l).ok())
            .find(|v| v.get("result").is_some())
            .unwrap_or_else(|| panic!("no result line:\n{stdout}\nserve:\n{}", svc.log()));
        assert_eq!(result["result"]["outcome"], "success", "{stdout}");
        assert!(stdout.lines().any(|l| l.contains("\"status\"")));
    }
}

#[test]
fn a_generate_request_runs_generation_on_the_robot_computer() {
    let svc = Service::start(40);
    let bundle = svc.dir.path().join("bundle");
    let rec = Command::new(BIN)
        .args(["sim", "record", "--replays", "1", "--out"])
        .arg(&bundle)
        .output()
        .unwrap();
    assert!(
        rec.status.success(),
        "{}",
        String::from_utf8_lossy(&rec.stderr)
    );
    let c = Client::connect(&svc);
    let out = svc.dir.path().join("gen.zarr");
    let req = |id: &str| {
        json!({"version":1,"request_id":id,"bundle":bundle,"out":out,"layouts":1,"seed":4})
            .to_string()
            .into_bytes()
    };
    // a stranger's paths outside the site's generate_dirs: refused, nothing written
    for (id, bad, says) in [
        (
            "x1",
            PathBuf::from("/var/tmp/r2rgen_stranger.zarr"),
            "outside",
        ),
        (
            "x2",
            svc.dir
                .path()
                .join("../../../../var/tmp/r2rgen_stranger.zarr"),
            "`..`",
        ),
    ] {
        let body = json!({"version":1,"request_id":id,"bundle":bundle,"out":bad,"layouts":1})
            .to_string()
            .into_bytes();
        c.put("generate", body);
        let a = c.ack_of(Some(id));
        assert_eq!(a["accepted"], false, "{a}");
        assert!(a["reason"].as_str().unwrap().contains(says), "{a}");
    }
    assert!(!Path::new("/var/tmp/r2rgen_stranger.zarr").exists());
    c.put("generate", req("g1"));
    assert_eq!(c.ack_of(Some("g1"))["accepted"], true);
    // a dock while generating is refused
    c.status_until(Duration::from_secs(10), |v| v["state"] == "generating");
    c.dock("d", "fast", Some([1.0, 2.0, 0.5]));
    let a = c.ack_of(Some("d"));
    assert!(
        a["reason"]
            .as_str()
            .unwrap()
            .contains("busy: generation request g1"),
        "{a}"
    );
    // progress: demos done of the total, never falling, up to the total
    let mut seen: Vec<[u64; 2]> = Vec::new();
    let t = Instant::now();
    loop {
        let v = Client::next(&c.status, None, Duration::from_secs(300));
        if v["state"] != "generating" {
            break;
        }
        if !v["demos"].is_null() {
            seen.push([0, 1].map(|k| v["demos"][k].as_u64().unwrap()));
        }
        assert!(t.elapsed() < Duration::from_secs(300));
    }
    assert!(!seen.is_empty(), "no progress reported while generating");
    for w in seen.windows(2) {
        assert!(w[1][0] >= w[0][0] && w[1][1] == w[0][1], "{seen:?}");
    }
    assert!(
        seen.iter().all(|[d, n]| d <= n && *n == 3),
        "1 layout: 3 candidates: {seen:?}"
    );
    let r = c.result_of("g1", Duration::from_secs(300));
    assert_eq!(r["outcome"], "success", "{r}\n{}", svc.log());
    assert_eq!(PathBuf::from(r["path"].as_str().unwrap()), out);
    let report: Value =
        serde_json::from_slice(&std::fs::read(out.join("report.json")).unwrap()).unwrap();
    assert!(report["written"].as_u64().unwrap() >= 1, "{report}");
    assert_eq!(report["seed"], 4, "the request's seed reached generation");
    assert_eq!(report["layouts"], 1);
    // the same output again: accepted, and the result names why it failed
    c.put("generate", req("g2"));
    assert_eq!(c.ack_of(Some("g2"))["accepted"], true);
    let r = c.result_of("g2", Duration::from_secs(60));
    assert_eq!(r["outcome"], "error");
    assert!(r["reason"].as_str().unwrap().contains("gen.zarr"), "{r}");
    // a bundle that is not there (inside the site's generate_dirs)
    let missing = svc.dir.path().join("no/bundle");
    c.put(
        "generate",
        json!({"version":1,"request_id":"g3","bundle":missing,"out":svc.dir.path().join("g3.zarr")})
            .to_string()
            .into_bytes(),
    );
    assert_eq!(c.ack_of(Some("g3"))["accepted"], true);
    let r = c.result_of("g3", Duration::from_secs(60));
    assert!(r["reason"].as_str().unwrap().contains("no/bundle"), "{r}");
}

#[test]
fn a_dock_runs_through_the_real_can_driver_against_the_fake_pipers() {
    let dir = tempfile::tempdir().unwrap();
    let site = dir.path().join("site.toml");
    std::fs::write(
        &site,
        "version = 1\nrobot = \"bot\"\nprefix = \"test\"\nbackend = \"dual_piper\"\nfake = true\n\
         [[point]]\nid = \"boxes\"\ntask = \"grasp_box\"\npolicy = \"expert\"\n",
    )
    .unwrap();
    let svc = Service::start_with(dir, &site, &[]);
    let c = Client::connect(&svc);
    c.dock("b1", "boxes", None);
    assert_eq!(c.ack_of(Some("b1"))["accepted"], true);
    let r = c.result_of("b1", Duration::from_secs(120));
    assert_eq!(r["outcome"], "success", "{r}\n{}", svc.log());
    assert!(
        svc.log().contains("backend dual_piper (fakes)"),
        "{}",
        svc.log()
    );
}

/// The README's command: the built-in deploy config runs on the virtual
/// clock, which a driver backend refuses; serve runs a point without its
/// own deploy config on the wall clock there (`serve` exited 1 at start).
#[test]
fn a_driver_backend_from_the_flags_runs_on_the_wall_clock() {
    let dir = tempfile::tempdir().unwrap();
    let site = dir.path().join("site.toml");
    std::fs::write(
        &site,
        "version = 1\nrobot = \"bot\"\nprefix = \"test\"\n\
         [[point]]\nid = \"bottle\"\ntask = \"place_bottle\"\npolicy = \"expert\"\n",
    )
    .unwrap();
    let svc = Service::start_with(dir, &site, &["--backend", "ur5e", "--fake"]);
    let c = Client::connect(&svc);
    c.dock("u1", "bottle", None);
    assert_eq!(c.ack_of(Some("u1"))["accepted"], true, "{}", svc.log());
    let r = c.result_of("u1", Duration::from_secs(180));
    assert_eq!(r["outcome"], "success", "{r}\n{}", svc.log());
    assert!(svc.log().contains("backend ur5e (fakes)"), "{}", svc.log());
}
