//! The command line's subcommands, one file per command group, and what
//! they share: the user-error and interrupt exit codes, JSON output.

pub mod annotate;
pub mod camera;
pub mod cloud;
pub mod deploy;
pub mod driver;
pub mod generate;
pub mod hw;
pub mod import;
pub mod inspect;
pub mod policy;
pub mod record;
pub mod robot;
pub mod serve;
pub mod sim;

use serde::Serialize;

/// An error the user can fix (bad argument or file): exit code 2.
#[derive(Debug)]
pub struct UserError(anyhow::Error);

impl std::fmt::Display for UserError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:#}", self.0)
    }
}
impl std::error::Error for UserError {}

pub fn user<E: Into<anyhow::Error>>(e: E) -> anyhow::Error {
    anyhow::Error::new(UserError(e.into()))
}

/// `ROS_PACKAGE_PATH`'s directories: where `package://` meshes resolve.
pub fn ros_package_path() -> Vec<std::path::PathBuf> {
    std::env::var_os("ROS_PACKAGE_PATH")
        .map(|v| std::env::split_paths(&v).collect())
        .unwrap_or_default()
}

/// A rig by built-in name or rig.toml path (what every `--robot` and a
/// task's `robot` take); a bad one is a user error naming `what`.
pub fn load_rig(spec: &str, what: &str) -> anyhow::Result<r2rgen::robot::Rig> {
    r2rgen::robot::load_rig(spec, &ros_package_path())
        .map_err(|e| user(anyhow::anyhow!("{what} {spec}: {e}")))
}

/// `rig`, checked to be the robot `task` runs on: the same rig `name`
/// (a user's copy of the UR5e rig with a camera moved keeps `name = "ur5e"`).
pub fn check_task_rig(
    task: &r2rgen::sim::task::TaskSpec,
    rig: &r2rgen::robot::Rig,
    what: &str,
) -> anyhow::Result<()> {
    let want = load_rig(&task.robot, &format!("task {} robot", task.name))?;
    if want.name != rig.name {
        let from = |r: &r2rgen::robot::Rig| {
            if r.builtin {
                String::new()
            } else {
                format!(" ({})", r.source.display())
            }
        };
        return Err(user(anyhow::anyhow!(
            "{what}: rig {}{}, but task {} runs on {}{}; a rig file's `name` says which robot it is",
            rig.name,
            from(rig),
            task.name,
            want.name,
            from(&want)
        )));
    }
    Ok(())
}

/// The rig of the bundle in `dir`: the built-in one its setup.toml names,
/// or its own copy under `rig/`.
pub fn bundle_rig(
    dir: &std::path::Path,
    setup: &r2rgen::source::Setup,
) -> anyhow::Result<r2rgen::robot::Rig> {
    r2rgen::source::bundle_rig(dir, setup).map_err(user)
}

/// Work stopped by Ctrl-C or SIGTERM: exit code 130.
#[derive(Debug)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "interrupted; {}", on_interrupt().after)
    }
}

/// What a first Ctrl-C or SIGTERM means to the running command: what it
/// does now, and what is left when it has exited (130).
#[derive(Debug, Clone, Copy)]
pub struct OnInterrupt {
    /// Printed at the signal: what stops.
    pub stopping: &'static str,
    /// The end of the exit's message: what was kept or removed.
    pub after: &'static str,
}

impl OnInterrupt {
    /// A command that writes an output (a dataset, a bundle, a model).
    pub const WRITER: Self = Self {
        stopping: "stopping after the current work; the partial output will be removed",
        after: "the partial output was removed",
    };
    /// A command that moves a robot (the sim's or a real one).
    pub const ROBOT: Self = Self {
        stopping: "stopping the episode: the robot holds, then stops",
        after: "the robot was stopped (a log written so far is complete up to the stop)",
    };
    /// The docking-point service.
    pub const SERVICE: Self = Self {
        stopping: "stopping the service: a running episode is stopped, then the session closes",
        after: "the service stopped",
    };
    /// A camera publisher.
    pub const PUBLISHER: Self = Self {
        stopping: "stopping the publisher after this frame",
        after: "the publisher stopped",
    };
}

static ON_INTERRUPT: std::sync::OnceLock<OnInterrupt> = std::sync::OnceLock::new();

fn on_interrupt() -> OnInterrupt {
    ON_INTERRUPT.get().copied().unwrap_or(OnInterrupt::WRITER)
}
impl std::error::Error for Interrupted {}

pub fn interrupted() -> anyhow::Error {
    anyhow::Error::new(Interrupted)
}

/// Ctrl-C / SIGTERM: the first asks running work to stop (what `on` says
/// it does; it exits 130); a second one exits at once.
pub fn install_interrupt_handler(on: OnInterrupt) {
    let _ = ON_INTERRUPT.set(on);
    let result = ctrlc::set_handler(|| {
        if r2rgen::interrupt::requested() {
            eprintln!("interrupted again: exiting now");
            std::process::exit(130);
        }
        eprintln!(
            "interrupt: {} (again to exit at once) ...",
            on_interrupt().stopping
        );
        r2rgen::interrupt::request();
    });
    if let Err(e) = result {
        tracing::warn!("no Ctrl-C handler: {e}");
    }
}

/// Pretty JSON on stdout; a closed pipe (`| head`) is not an error.
pub fn print_json<T: Serialize>(v: &T) -> anyhow::Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    let r = serde_json::to_writer_pretty(&mut out, v)
        .map_err(std::io::Error::from)
        .and_then(|()| writeln!(out));
    match r {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(()),
        other => Ok(other?),
    }
}
