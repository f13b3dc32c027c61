//! Helpers shared by the cross-process tests.
#![allow(dead_code)] // each test crate uses its own share of them

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output};
use std::time::{Duration, Instant};

/// A small tmpfs mounted for a test (a disk that fills up); unmounted when dropped. Mounting
/// needs root: the tests that use it are built ignored otherwise (see the build script).
pub struct Tmpfs(PathBuf);

impl Tmpfs {
    /// Mounts a tmpfs of `size` (e.g. "2m") at `dir`.
    pub fn mount(dir: &Path, size: &str) -> Self {
        std::fs::create_dir_all(dir).unwrap();
        let o = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir)
            .output()
            .unwrap();
        assert!(o.status.success(), "mount tmpfs at {}: {}", dir.display(), String::from_utf8_lossy(&o.stderr));
        Self(dir.to_path_buf())
    }

    /// Where it is mounted.
    pub fn path(&self) -> &Path {
        &self.0
    }

    /// Fills it, leaving about `leave` bytes free; returns the filler file (remove it to free space).
    pub fn fill(&self, leave: u64) -> PathBuf {
        let p = self.0.join("filler");
        // SAFETY: statvfs into a zeroed struct with a valid C path.
        let free = unsafe {
            let c = std::ffi::CString::new(self.0.as_os_str().as_encoded_bytes()).unwrap();
            let mut st: libc::statvfs = std::mem::zeroed();
            assert_eq!(libc::statvfs(c.as_ptr(), &mut st), 0);
            st.f_bavail as u64 * st.f_frsize as u64
        };
        std::fs::write(&p, vec![1u8; free.saturating_sub(leave) as usize]).unwrap();
        p
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.0).status();
    }
}

/// A tiny synthetic world (seed 3, 700 images, JPEG) as a store at `dir`.
pub fn tiny_store(dir: &Path) {
    let world = quarry_world::World::generate(quarry_world::WorldConfig::new(3, 700));
    let opts = quarry_store::BuildOptions {
        encode: quarry_store::EncodeOptions { codec: quarry_store::Codec::Jpeg, ..Default::default() },
        metadata_only: false,
        source: "launch test".into(),
    };
    world.write_store(dir, opts, false, &|_, _| {}).unwrap();
}

/// The project's venv python (made by `.ci/setup`; `$QUARRY_PYTHON` overrides it).
pub fn python() -> PathBuf {
    let p = std::env::var_os("QUARRY_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(&std::env::var("HOME").expect("HOME")).join(".cache/quarry/venv/bin/python"));
    assert!(p.exists(), "{} not found: run `bash .ci/setup` (it installs the python venv)", p.display());
    p
}

/// The latest step in the metrics file (0 before the first record).
pub fn metrics_step(logs: &Path) -> u64 {
    std::fs::read_to_string(logs.join("metrics.jsonl"))
        .ok()
        .and_then(|t| t.lines().last().and_then(|l| serde_json::from_str::<serde_json::Value>(l).ok()))
        .and_then(|v| v["step"].as_u64())
        .unwrap_or(0)
}

/// Waits until the launch (`child`) has reported `step` in its metrics (it must not end first).
pub fn wait_for_step(logs: &Path, child: &mut Child, step: u64) {
    let t = Instant::now();
    while metrics_step(logs) < step {
        assert!(child.try_wait().unwrap().is_none(), "the launch ended before step {step}");
        assert!(t.elapsed() < Duration::from_secs(120), "watchdog: no step {step} after 120 s");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Pids of the launch's processes of one role (`quarry serve <role> ... --run-id <run> --worker <w>`).
pub fn pids_of(run: &str, role: &str, worker: usize) -> Vec<i32> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else { continue };
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else { continue };
        let args: Vec<String> = cmd.split(|&b| b == 0).map(|a| String::from_utf8_lossy(a).into_owned()).collect();
        let has = |k: &str, v: &str| args.windows(2).any(|w| w[0] == k && w[1] == v);
        if args.get(1).is_some_and(|a| a == "serve")
            && args.get(2).is_some_and(|a| a == role)
            && has("--run-id", run)
            && (has("--worker", &worker.to_string()) || (worker == 0 && !args.iter().any(|a| a == "--worker")))
        {
            out.push(pid);
        }
    }
    out
}

/// `kill -9` of the one process of that role and worker.
pub fn kill9(run: &str, role: &str, worker: usize) {
    let pids = pids_of(run, role, worker);
    assert_eq!(pids.len(), 1, "one {role} {worker} of run {run}");
    // SAFETY: plain kill(2) of a process this test started (through the launcher).
    unsafe { libc::kill(pids[0], libc::SIGKILL) };
}

/// The `quarry` binary under test (warn-level logs, 2 rayon threads).
pub fn quarry() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_quarry"));
    c.env("RUST_LOG", "warn").env("RAYON_NUM_THREADS", "2");
    c
}

/// `quarry args`, run to its end.
pub fn run(args: &[&str]) -> Output {
    quarry().args(args).output().expect("quarry runs")
}

/// `quarry args`, which must succeed: its standard output.
pub fn ok(args: &[&str]) -> String {
    let out = run(args);
    assert!(out.status.success(), "quarry {args:?} failed:\n{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}
