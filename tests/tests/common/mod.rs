//! What the process-level tests share: finding the workspace's binaries
//! and running one as a child whose output lines are collected.
#![allow(dead_code)] // each test binary uses its own part of this

use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Say `line` on the real stderr: libtest captures `println!` of passing
/// tests, and whether a test ran on a real bus must show in every report.
pub fn report(line: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr().lock(), "{line}");
}

/// The path of the workspace binary `name`.
pub fn bin(name: &str) -> PathBuf {
    if let Ok(dir) = std::env::var("RHEO_BIN_DIR") {
        return Path::new(&dir).join(name);
    }
    // target/debug/deps/vcan-… → target/debug/NAME
    let exe = std::env::current_exe().expect("test binary path");
    exe.parent()
        .and_then(Path::parent)
        .map(|d| d.join(name))
        .expect("target dir")
}

/// A child process whose stdout lines (and stderr) are collected.
pub struct Proc {
    pub name: String,
    pub child: Child,
    pub lines: Arc<Mutex<Vec<String>>>,
    pub stderr: Arc<Mutex<String>>,
}

impl Proc {
    pub fn spawn(name: &str, cmd: &mut Command) -> Proc {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("starting {name}: {e}"));
        let lines = Arc::new(Mutex::new(Vec::new()));
        let stderr = Arc::new(Mutex::new(String::new()));
        let out = child.stdout.take().unwrap();
        let l = lines.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                l.lock().unwrap().push(line);
            }
        });
        let err = child.stderr.take().unwrap();
        let e = stderr.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                let mut s = e.lock().unwrap();
                s.push_str(&line);
                s.push('\n');
            }
        });
        Proc {
            name: name.into(),
            child,
            lines,
            stderr,
        }
    }

    /// The stdout lines that carry a store id (what the service reported
    /// and committed), with their ids, in order.
    pub fn reported(&self) -> Vec<(i64, String)> {
        self.lines
            .lock()
            .unwrap()
            .iter()
            .filter_map(|l| {
                let v: Value = serde_json::from_str(l).ok()?;
                Some((v["id"].as_i64()?, l.clone()))
            })
            .collect()
    }

    /// The last `n` stdout lines and all of stderr, for a failure message.
    pub fn context(&self, n: usize) -> String {
        let lines = self.lines.lock().unwrap();
        let tail: Vec<&str> = lines
            .iter()
            .rev()
            .take(n)
            .rev()
            .map(String::as_str)
            .collect();
        format!(
            "last lines of {}:\n{}\nstderr:\n{}",
            self.name,
            tail.join("\n"),
            self.stderr.lock().unwrap()
        )
    }

    pub fn json(&self) -> Vec<Value> {
        self.lines
            .lock()
            .unwrap()
            .iter()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect()
    }

    /// Wait until a JSON line satisfies `pred`; returns it.
    pub fn wait_for(
        &mut self,
        what: &str,
        limit: Duration,
        pred: impl Fn(&Value) -> bool,
    ) -> Value {
        let t0 = Instant::now();
        loop {
            if let Some(v) = self.json().into_iter().find(|v| pred(v)) {
                return v;
            }
            if let Ok(Some(status)) = self.child.try_wait() {
                panic!(
                    "{} exited ({status}) before {what}; stderr:\n{}",
                    self.name,
                    self.stderr.lock().unwrap()
                );
            }
            if t0.elapsed() > limit {
                panic!(
                    "{}: no {what} after {limit:?}; last lines:\n{}\nstderr:\n{}",
                    self.name,
                    self.lines
                        .lock()
                        .unwrap()
                        .iter()
                        .rev()
                        .take(8)
                        .cloned()
                        .collect::<Vec<_>>()
                        .join("\n"),
                    self.stderr.lock().unwrap()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The HTTP address `rheod demo --http` says on stderr (`rheod demo:
    /// http://ADDR/`), waiting up to two minutes for it.
    pub fn http_addr(&self) -> std::net::SocketAddr {
        let t0 = Instant::now();
        loop {
            let err = self.stderr.lock().unwrap().clone();
            if let Some(addr) = err
                .lines()
                .find_map(|l| l.strip_prefix("rheod demo: http://"))
                .and_then(|l| l.split('/').next())
                .and_then(|a| a.parse().ok())
            {
                return addr;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(120),
                "{}: no HTTP address: {err}",
                self.name
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    pub fn signal(&self, sig: &str) {
        let _ = Command::new("kill")
            .args([sig, &self.child.id().to_string()])
            .status();
    }

    /// SIGTERM (SIGINT for candump) and wait; returns the exit status.
    pub fn stop(&mut self, sig: &str) -> std::process::ExitStatus {
        self.signal(sig);
        let t0 = Instant::now();
        loop {
            if let Ok(Some(s)) = self.child.try_wait() {
                return s;
            }
            if t0.elapsed() > Duration::from_secs(20) {
                let _ = self.child.kill();
                panic!("{} did not stop on {sig}", self.name);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
