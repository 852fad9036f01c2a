//! The systemd units in `deploy/systemd/`: supervised for liveness, hardened,
//! and only serial-ingress may open a device; `systemd-analyze`'s offline
//! security score must stay below 2.0 ("SAFE" or "OK"). `make deps` installs
//! systemd-analyze (Debian's `systemd`; no systemd init is needed).

use hybridnav_e2e::root;
use std::process::Command;

const SERVICES: [&str; 4] = ["serial-ingress", "prompt-builder", "llm-worker", "feedback-evaluator"];

fn unit(name: &str) -> (std::path::PathBuf, String) {
    let p = root().join(format!("deploy/systemd/hybridnav-{name}.service"));
    let text = std::fs::read_to_string(&p).unwrap();
    (p, text)
}

fn has(text: &str, line: &str) -> bool {
    text.lines().any(|l| l.trim() == line)
}

/// Whether a directive (not a comment that names it) sets `key`.
fn sets(text: &str, key: &str) -> bool {
    text.lines().any(|l| l.trim().strip_prefix(key).is_some_and(|r| r.trim_start().starts_with('=')))
}

#[test]
fn every_unit_is_watched_hardened_and_keeps_retrying() {
    for name in SERVICES {
        let (_, t) = unit(name);
        for line in [
            "Type=notify",
            "WatchdogSec=10s",
            "Restart=always",
            "StartLimitIntervalSec=0",
            "ProtectSystem=strict",
            "PrivateTmp=yes",
            "RestrictAddressFamilies=AF_UNIX",
            "IPAddressDeny=any",
            "DevicePolicy=closed",
            "UMask=0077",
            "NoNewPrivileges=yes",
        ] {
            assert!(has(&t, line), "{name}: missing {line}");
        }
        assert!(!sets(&t, "DynamicUser"), "{name}: DynamicUser would remove iceoryx2's shared memory");
        assert!(!has(&t, "PrivateDevices=yes"), "{name}: a private /dev would split /dev/shm");
        assert_eq!(sets(&t, "DeviceAllow"), name == "serial-ingress", "{name}: only serial-ingress opens a device");
        assert_eq!(sets(&t, "MemoryMax"), name == "llm-worker", "{name}");
    }
}

#[test]
fn systemd_analyze_scores_every_unit_safe() {
    let probe = Command::new("systemd-analyze")
        .arg("--version")
        .output()
        .expect("systemd-analyze missing: make deps installs it (Debian package systemd)");
    assert!(probe.status.success());
    for name in SERVICES {
        let (p, _) = unit(name);
        let out = Command::new("systemd-analyze").args(["security", "--offline=true"]).arg(&p).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let last = text.lines().last().unwrap_or_default();
        let score: f64 = last
            .split("hybridnav-")
            .nth(1)
            .and_then(|r| r.split(':').nth(1))
            .and_then(|r| r.split_whitespace().next())
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("{name}: no score in {last:?}"));
        assert!(score < 2.0, "{name}: exposure {score} ({last})");
    }
}
