//! `tracker serve` as a user runs it: the built binary as a child process, its stderr in a file
//! (or a pipe nobody reads), driven with curl; stopped with SIGTERM.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use super::net::free_port;

/// Where the service's stderr goes.
pub enum Log {
    /// A file, read back with [`Served::log`].
    File,
    /// A pipe that is never read: a service whose log reader stalls must keep serving.
    UnreadPipe,
}

pub struct Served {
    child: Child,
    pub http: u16,
    pub zenoh: u16,
    pub dir: tempfile::TempDir,
    log: Option<PathBuf>,
}

impl Served {
    /// Starts `tracker serve` on free loopback ports with `args` after them and `env` on top of
    /// this process's environment (without `RUST_LOG` unless `env` sets it), and waits until
    /// `/readyz` answers 200.
    pub fn start(args: &[&str], env: &[(&str, &str)], log: Log) -> Served {
        Served::start_at(free_port(), free_port(), args, env, log)
    }

    /// [`Served::start`] on the given loopback ports (a restart where the last one ran).
    pub fn start_at(
        http: u16,
        zenoh: u16,
        args: &[&str],
        env: &[(&str, &str)],
        log: Log,
    ) -> Served {
        let dir = tempfile::tempdir().unwrap();
        let mut command = Command::new(env!("CARGO_BIN_EXE_tracker"));
        command
            .current_dir(dir.path())
            .args(["serve", "--http", &format!("127.0.0.1:{http}")])
            .args(["--zenoh-listen", &format!("tcp/127.0.0.1:{zenoh}")])
            .args(args)
            .env_remove("RUST_LOG")
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(Stdio::null());
        let log = match log {
            Log::File => {
                let path = dir.path().join("serve.log");
                command.stderr(std::fs::File::create(&path).unwrap());
                Some(path)
            }
            Log::UnreadPipe => {
                command.stderr(Stdio::piped());
                None
            }
        };
        let child = command.spawn().expect("tracker serve starts");
        let served = Served {
            child,
            http,
            zenoh,
            dir,
            log,
        };
        let started = Instant::now();
        while served.curl(&["/readyz"]).0 != 200 {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "not ready after 30 s: {}",
                served.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
        served
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.http)
    }

    /// curl with `args`, the first of which is a path on the service: (status, body). Every
    /// call has a time limit, so a service that stops answering fails the test.
    pub fn curl(&self, args: &[&str]) -> (u16, String) {
        let (path, rest) = args.split_first().expect("a path");
        let out = Command::new("curl")
            .args(["-s", "--max-time", "20", "-o", "-", "-w", "\n%{http_code}"])
            .args(rest)
            .arg(self.url(path))
            .output()
            .expect("curl runs");
        let text = String::from_utf8_lossy(&out.stdout).into_owned();
        let (body, status) = text.rsplit_once('\n').unwrap_or(("", &text));
        (status.trim().parse().unwrap_or(0), body.to_string())
    }

    /// POSTs `body` (a file's bytes) with content type `kind` to `path`.
    pub fn post(&self, path: &str, kind: &str, body: &[u8]) -> (u16, String) {
        let file = self.dir.path().join(format!("body-{}", free_port()));
        std::fs::write(&file, body).unwrap();
        let data = format!("@{}", file.display());
        let header = format!("content-type: {kind}");
        self.curl(&[path, "-X", "POST", "-H", &header, "--data-binary", &data])
    }

    /// Creates a session from a JSON spec; panics unless the answer is 201.
    pub fn create(&self, spec: &serde_json::Value) {
        let (status, body) = self.post(
            "/v1/sessions",
            "application/json",
            spec.to_string().as_bytes(),
        );
        assert_eq!(status, 201, "{body}");
    }

    /// A counter of `/metrics` (0 when absent).
    pub fn metric(&self, line_start: &str) -> f64 {
        let (_, text) = self.curl(&["/metrics"]);
        text.lines()
            .find_map(|l| l.strip_prefix(line_start)?.trim().parse().ok())
            .unwrap_or(0.0)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// What the service wrote on stderr so far (files only).
    pub fn log(&self) -> String {
        self.log
            .as_deref()
            .map(|p| std::fs::read_to_string(p).unwrap_or_default())
            .unwrap_or_default()
    }

    pub fn log_path(&self) -> Option<&Path> {
        self.log.as_deref()
    }

    /// SIGTERM, then waits up to `limit` for the exit: (status, how long it took).
    pub fn terminate(mut self, limit: Duration) -> (ExitStatus, Duration, String) {
        let sent = Instant::now();
        let kill = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(kill.success());
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                let log = self.log();
                return (status, sent.elapsed(), log);
            }
            if sent.elapsed() > limit {
                let _ = self.child.kill();
                panic!(
                    "tracker serve did not exit within {limit:?} of SIGTERM: {}",
                    self.log()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The directory of the outside clients' executables (`tools/setup_clients.sh`), which
/// `scripts/test.sh` exports. Under CI its absence fails the test; elsewhere the test is
/// skipped with a message.
pub fn clients_bin(test: &str) -> Option<PathBuf> {
    match std::env::var_os("TRACKER_CLIENTS_BIN") {
        Some(dir) => Some(PathBuf::from(dir)),
        None if std::env::var_os("CI").is_some() => {
            panic!("{test}: TRACKER_CLIENTS_BIN is unset under CI; run scripts/test.sh")
        }
        None => {
            eprintln!("SKIPPED {test}: TRACKER_CLIENTS_BIN unset (run tools/setup_clients.sh, or scripts/test.sh)");
            None
        }
    }
}

/// The start of a Python script run with the outside clients' python (`clients_bin`): a Zenoh
/// peer (`eclipse-zenoh`) of the endpoint in `sys.argv[1]`, once the service shows up, as
/// `session`.
pub const PYTHON_ZENOH_PEER: &str = r#"
import json, sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
conf.insert_json5("scouting/multicast/enabled", "false")
session = zenoh.open(conf)
deadline = time.time() + 20
while not list(session.info.peers_zid()):
    if time.time() > deadline:
        sys.exit("the service never showed up as a peer")
    time.sleep(0.05)
"#;
