//! Real-time scheduling of the control thread (opt-in, Linux): SCHED_FIFO
//! at a priority and the process's memory locked, what real-time robot
//! loops (ros2_control's, the UR driver's) ask of the OS. A refusal (no
//! CAP_SYS_NICE, an `rtprio` limit of 0, a container) is reported, not
//! fatal: the loop runs at normal priority and says so.

/// What the loop asks of the OS for its control thread.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Realtime {
    /// SCHED_FIFO priority, 1 to 99 (`loop.realtime_priority`).
    pub priority: i32,
    /// Lock every page of the process in memory (`loop.lock_memory`).
    pub lock_memory: bool,
}

/// What the OS granted; dropping it restores the thread's scheduling and
/// unlocks the memory it locked.
#[derive(Debug)]
pub struct RealtimeGuard {
    /// The thread's policy and priority before.
    before: Option<(i32, i32)>,
    locked: bool,
    /// One line: what was granted and what was refused, with why.
    pub report: String,
}

impl Realtime {
    /// Asks for it on the calling thread.
    pub fn enter(&self) -> RealtimeGuard {
        let mut report = Vec::new();
        let mut before = None;
        #[cfg(target_os = "linux")]
        // SAFETY: plain libc calls on the calling thread with initialized
        // arguments; failures are reported through errno
        if self.priority > 0 {
            let me = unsafe { libc::pthread_self() };
            let mut policy = 0;
            let mut old = libc::sched_param { sched_priority: 0 };
            if unsafe { libc::pthread_getschedparam(me, &mut policy, &mut old) } == 0 {
                let p = libc::sched_param {
                    sched_priority: self.priority,
                };
                let rc = unsafe { libc::pthread_setschedparam(me, libc::SCHED_FIFO, &p) };
                if rc == 0 {
                    before = Some((policy, old.sched_priority));
                    report.push(format!("SCHED_FIFO priority {}", self.priority));
                } else {
                    report.push(format!(
                        "SCHED_FIFO priority {} refused ({}; needs CAP_SYS_NICE or an rtprio limit, e.g. /etc/security/limits.d)",
                        self.priority,
                        std::io::Error::from_raw_os_error(rc)
                    ));
                }
            }
        }
        let mut locked = false;
        if self.lock_memory {
            #[cfg(target_os = "linux")]
            // SAFETY: mlockall takes flags only
            unsafe {
                if libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) == 0 {
                    locked = true;
                    report.push("memory locked".into());
                } else {
                    report.push(format!(
                        "memory locking refused ({}; needs CAP_IPC_LOCK or a memlock limit)",
                        std::io::Error::last_os_error()
                    ));
                }
            }
        }
        #[cfg(not(target_os = "linux"))]
        report.push("real-time scheduling: not on this OS".into());
        RealtimeGuard {
            before,
            locked,
            report: report.join(", "),
        }
    }
}

impl RealtimeGuard {
    /// Whether SCHED_FIFO was granted.
    pub fn scheduled(&self) -> bool {
        self.before.is_some()
    }
}

impl Drop for RealtimeGuard {
    fn drop(&mut self) {
        #[cfg(target_os = "linux")]
        // SAFETY: restores what pthread_getschedparam returned, on the
        // thread that set it (the guard lives on the control thread's stack)
        unsafe {
            if let Some((policy, priority)) = self.before {
                let p = libc::sched_param {
                    sched_priority: priority,
                };
                let _ = libc::pthread_setschedparam(libc::pthread_self(), policy, &p);
            }
            if self.locked {
                let _ = libc::munlockall();
            }
        }
    }
}

#[cfg(all(test, target_os = "linux"))]
mod tests {
    use super::*;

    fn policy_now() -> i32 {
        let mut policy = -1;
        let mut p = libc::sched_param { sched_priority: 0 };
        // SAFETY: reads the calling thread's scheduling into locals
        unsafe { libc::pthread_getschedparam(libc::pthread_self(), &mut policy, &mut p) };
        policy
    }

    /// Granted (root, CAP_SYS_NICE) or refused (a container), the report
    /// says which, and the thread is back to its scheduling after.
    #[test]
    fn the_control_thread_is_real_time_while_the_guard_lives_and_restored_after() {
        let before = policy_now();
        std::thread::spawn(move || {
            let g = Realtime {
                priority: 10,
                lock_memory: false,
            }
            .enter();
            assert!(g.report.contains("SCHED_FIFO priority 10"), "{}", g.report);
            if g.scheduled() {
                assert_eq!(policy_now(), libc::SCHED_FIFO);
                assert!(!g.report.contains("refused"), "{}", g.report);
            } else {
                assert!(g.report.contains("refused"), "{}", g.report);
            }
            drop(g);
            assert_eq!(policy_now(), before);
        })
        .join()
        .unwrap();
        // priority 0 asks for no scheduling change at all
        let g = Realtime {
            priority: 0,
            lock_memory: false,
        }
        .enter();
        assert!(!g.scheduled() && g.report.is_empty(), "{}", g.report);
    }
}
