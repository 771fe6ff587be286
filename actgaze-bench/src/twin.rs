//! The PyTorch twin (`bench/twin.py serve`) as a persistent subprocess: `step N` in, one JSON
//! line of the twin's own step timings out, so that each round of [`crate::alternate`] times
//! Rust and torch back to back. Every failure (no python3, a crash, a hang, an unexpected line)
//! becomes a reason string that the benchmark reports instead of stopping.

use std::io::{BufRead, BufReader, Write};
use std::path::Path;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::time::{Duration, Instant};

use serde_json::Value;

/// How long the twin may take to start (the first start installs torch into bench/.venv).
const TWIN_START: Duration = Duration::from_secs(3600);
/// How long one twin training step may take before the twin counts as hung.
const TWIN_STEP: Duration = Duration::from_secs(120);

/// The PyTorch twin in its persistent mode: `step N` in, one JSON line of timings out.
pub struct Twin {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<String>,
    /// The twin's `ready` line (torch version, threads, device, parameters).
    pub info: Value,
    /// Why it stopped answering, once it has.
    pub error: Option<String>,
}

impl Twin {
    /// Starts `python3 bench/twin.py serve` for `config` and waits for it to be ready.
    pub fn start(
        root: &Path,
        config: &Path,
        batch: usize,
        threads: usize,
        device: &str,
    ) -> Result<Self, String> {
        let script = root.join("bench/twin.py");
        let mut child = Command::new("python3")
            .arg(&script)
            .arg("serve")
            .arg("--config")
            .arg(config)
            .args(["--batch", &batch.to_string()])
            .args(["--threads", &threads.to_string()])
            .args(["--device", device])
            .current_dir(root)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| match e.kind() {
                std::io::ErrorKind::NotFound => "python3 is not on PATH".to_string(),
                _ => format!("cannot start python3 {}: {e}", script.display()),
            })?;
        let stdin = child.stdin.take().ok_or("the twin has no stdin")?;
        let stdout = child.stdout.take().ok_or("the twin has no stdout")?;
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let mut twin = Twin {
            child,
            stdin,
            lines,
            info: Value::Null,
            error: None,
        };
        let ready = twin.answer(TWIN_START)?;
        if ready.get("ready").and_then(Value::as_bool) != Some(true) {
            return Err(format!("unexpected first line from the twin: {ready}"));
        }
        twin.info = ready;
        Ok(twin)
    }

    /// The next JSON line, or why there is none.
    fn answer(&mut self, timeout: Duration) -> Result<Value, String> {
        let line = match self.lines.recv_timeout(timeout) {
            Ok(line) => line,
            Err(RecvTimeoutError::Timeout) => {
                return Err(format!(
                    "no answer from the twin within {} s",
                    timeout.as_secs()
                ));
            }
            Err(RecvTimeoutError::Disconnected) => {
                let status = self
                    .child
                    .wait()
                    .map_or_else(|e| e.to_string(), |s| s.to_string());
                return Err(format!(
                    "the twin exited ({status}); see its messages above"
                ));
            }
        };
        let value: Value = serde_json::from_str(&line)
            .map_err(|e| format!("the twin printed `{line}`, not JSON: {e}"))?;
        if let Some(error) = value.get("error").and_then(Value::as_str) {
            return Err(error.to_string());
        }
        Ok(value)
    }

    /// Runs `n` twin training steps; their seconds as the twin timed them (empty once failed).
    pub fn steps(&mut self, n: usize) -> Vec<f64> {
        if self.error.is_some() {
            return Vec::new();
        }
        let result = writeln!(self.stdin, "step {n}")
            .and_then(|()| self.stdin.flush())
            .map_err(|e| format!("cannot write to the twin: {e}"))
            .and_then(|()| self.answer(TWIN_STEP * n.max(1) as u32));
        let times = result.and_then(|v| {
            v.get("times_s")
                .and_then(Value::as_array)
                .map(|a| a.iter().filter_map(Value::as_f64).collect::<Vec<_>>())
                .filter(|t| t.len() == n)
                .ok_or_else(|| format!("unexpected answer from the twin: {v}"))
        });
        match times {
            Ok(t) => t,
            Err(e) => {
                tracing::warn!("twin: {e}");
                self.error = Some(e);
                Vec::new()
            }
        }
    }
}

impl Drop for Twin {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit").and_then(|()| self.stdin.flush());
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
