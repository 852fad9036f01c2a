//! The live view: `hybridnav up --viz` runs `hybridnav-viz`, which serves the
//! bus over Foxglove's WebSocket protocol with the captures' topics and
//! schemas. A real WebSocket client (tungstenite) subscribes to
//! `/mcu/telemetry` while a committed capture's MCU traffic is replayed into
//! the pty, and must receive that telemetry, decoded.

use hybridnav_capture::Direction;
use hybridnav_e2e::*;
use hybridnav_harness::Monitor;
use hybridnav_protocol::{Decoder, Message};
use std::net::TcpListener;
use std::time::{Duration, Instant};
use tungstenite::Message as Ws;
use tungstenite::client::IntoClientRequest;
use tungstenite::stream::MaybeTlsStream;

type Socket = tungstenite::WebSocket<MaybeTlsStream<std::net::TcpStream>>;

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}

/// Connects with Foxglove's subprotocol, retrying while the server starts.
fn connect(port: u16, timeout: Duration) -> Socket {
    let end = Instant::now() + timeout;
    loop {
        let mut req = format!("ws://127.0.0.1:{port}").into_client_request().unwrap();
        req.headers_mut().insert("Sec-WebSocket-Protocol", "foxglove.sdk.v1".parse().unwrap());
        match tungstenite::connect(req) {
            Ok((ws, _)) => {
                if let MaybeTlsStream::Plain(s) = ws.get_ref() {
                    s.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
                }
                return ws;
            }
            Err(e) if Instant::now() < end => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => panic!("no live view on port {port}: {e}"),
        }
    }
}

/// The next message within the socket's read timeout, if any.
fn next(ws: &mut Socket) -> Option<Ws> {
    read(ws).unwrap_or_else(|e| panic!("the live view's socket failed: {e}"))
}

/// [`next`], or the socket's end.
fn read(ws: &mut Socket) -> Result<Option<Ws>, tungstenite::Error> {
    match ws.read() {
        Ok(m) => Ok(Some(m)),
        Err(tungstenite::Error::Io(e))
            if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
        {
            Ok(None)
        }
        Err(e) => Err(e),
    }
}

/// CPU time (user + system, clock ticks of 10 ms) of the live view and of
/// serial-ingress, from /proc, found by the pids in their heartbeats.
fn cpu_of(m: &mut Monitor) -> std::collections::HashMap<&'static str, u64> {
    let _ = m.wait_for_all(&["hybridnav-viz", "serial-ingress"], Duration::from_secs(5));
    let mut out = std::collections::HashMap::new();
    for name in ["hybridnav-viz", "serial-ingress"] {
        let Some(pid) = m.latest.get(name).map(|h| h.pid) else { continue };
        let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else { continue };
        // Fields after the command's closing parenthesis; utime and stime are the 12th and 13th.
        let rest = stat.rsplit_once(')').map(|(_, r)| r).unwrap_or("");
        let f: Vec<&str> = rest.split_whitespace().collect();
        let tick = |i: usize| f.get(i).and_then(|x| x.parse::<u64>().ok()).unwrap_or(0);
        out.insert(name, tick(11) + tick(12));
    }
    out
}

#[test]
fn the_live_view_serves_decoded_telemetry_to_a_websocket_client_while_a_capture_replays() {
    let _x = exclusive();
    let mut cfg = base_config();
    cfg.llm.fallback_only = true;
    let port = free_port();
    let bind = format!("127.0.0.1:{port}");
    let mut rig = Rig::start_with(cfg, "viz", false, &["--viz", "--viz-bind", &bind]);
    let mut ws = connect(port, Duration::from_secs(30));

    // The advertisement: the captures' topics, schemas that name the fields.
    let end = Instant::now() + Duration::from_secs(10);
    let telemetry_channel = loop {
        assert!(Instant::now() < end, "no advertisement of /mcu/telemetry");
        let Some(Ws::Text(t)) = next(&mut ws) else { continue };
        let v: serde_json::Value = serde_json::from_str(&t).unwrap();
        if v["op"] != "advertise" {
            continue;
        }
        let found = v["channels"].as_array().unwrap().iter().find(|c| c["topic"] == "/mcu/telemetry").cloned();
        if let Some(c) = found {
            assert_eq!((c["encoding"].as_str(), c["schemaName"].as_str()), (Some("json"), Some("hybridnav.Telemetry")));
            assert!(c["schema"].as_str().unwrap().contains("distances_mm"), "{c}");
            break c["id"].as_u64().unwrap();
        }
    };
    let subscribe =
        serde_json::json!({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": telemetry_channel}]});
    ws.send(Ws::Text(subscribe.to_string().into())).unwrap();

    // Replay the capture's MCU side into the pty, ten times its speed, until
    // the client has received a few telemetry messages.
    let cap = hybridnav_capture::read(&root().join("tests/captures/static-q-llm.mcap")).unwrap();
    let sent: Vec<_> = cap.direction(Direction::McuToPi).collect();
    let mut want = std::collections::HashMap::new();
    let mut dec: Decoder = Decoder::new();
    for r in &sent {
        for m in dec.feed(&r.bytes).flatten() {
            if let Message::Telemetry(t) = m {
                want.insert(t.seq, t.distances_mm);
            }
        }
    }
    let mut m = Monitor::new(&rig.services.config, "viz-test").unwrap();
    let cpu_before = cpu_of(&mut m);
    let (t0, start) = (sent[0].t_ns, Instant::now());
    let mut got = Vec::new();
    let mut i = 0;
    let end = Instant::now() + Duration::from_secs(60);
    // The whole capture (its traffic, ten times as fast), then what is still in flight.
    let mut quiet_since = None;
    while Instant::now() < end {
        while i < sent.len() && Duration::from_nanos((sent[i].t_ns - t0) / 10) <= start.elapsed() {
            rig.mcu.send_raw(&sent[i].bytes);
            i += 1;
        }
        match next(&mut ws) {
            Some(Ws::Binary(b)) => {
                // Foxglove's message data: opcode 1, subscription id (u32 LE), log time (u64 LE), payload.
                assert_eq!(b[0], 1, "opcode");
                assert_eq!(u32::from_le_bytes(b[1..5].try_into().unwrap()), 7, "subscription id");
                let v: serde_json::Value = serde_json::from_slice(&b[13..]).unwrap();
                got.push((v["seq"].as_u64().unwrap() as u32, v["distances_mm"].clone()));
                quiet_since = None;
            }
            _ if i == sent.len() => {
                let q = *quiet_since.get_or_insert_with(Instant::now);
                if q.elapsed() > Duration::from_secs(1) {
                    break;
                }
            }
            _ => {}
        }
    }
    assert!(got.len() >= 5, "{} telemetry messages received after {i} of {} records", got.len(), sent.len());
    for (seq, d) in &got {
        let w = want.get(seq).unwrap_or_else(|| panic!("telemetry {seq} is not in the capture"));
        assert_eq!(d, &serde_json::json!(w), "telemetry {seq}");
    }
    // What it cost, beside serial-ingress on the same traffic (printed, not asserted).
    let cpu_after = cpu_of(&mut m);
    for name in ["hybridnav-viz", "serial-ingress"] {
        let ms = |c: &std::collections::HashMap<&str, u64>| c.get(name).copied().unwrap_or(0) * 10;
        eprintln!(
            "cpu {name}: {} ms over the replay ({} records, {} telemetry to the client, {:.1} s)",
            ms(&cpu_after).saturating_sub(ms(&cpu_before)),
            sent.len(),
            got.len(),
            start.elapsed().as_secs_f64()
        );
    }

    // Its heartbeat counts what it served and the client.
    let ok = m.wait_for("hybridnav-viz", Duration::from_secs(5), |c| {
        c.get("forwarded").copied().unwrap_or(0) >= 5 && c.get("clients") == Some(&1)
    });
    assert!(ok.unwrap_or(false), "hybridnav-viz counters: {:?}", m.counters("hybridnav-viz"));
    drop(ws);
    assert!(rig.services.stop(Duration::from_secs(5)), "the services did not stop");
}

/// Subscribes to each of `topics` as it is advertised (`subs`: subscription
/// id, topic, channel id). A subscription the server answers with "unknown
/// channel" — it can come in just before the server has registered a channel
/// it advertised — is sent again.
fn subscribe_advertised(ws: &mut Socket, text: &str, topics: &[&str], subs: &mut Vec<(u32, String, u64)>) {
    let v: serde_json::Value = serde_json::from_str(text).unwrap();
    let send = |ws: &mut Socket, id: u32, channel: u64| {
        let s = serde_json::json!({"op": "subscribe", "subscriptions": [{"id": id, "channelId": channel}]});
        ws.send(Ws::Text(s.to_string().into())).unwrap();
    };
    if v["op"] == "status" && v["message"].as_str().is_some_and(|m| m.starts_with("Unknown channel ID")) {
        std::thread::sleep(Duration::from_millis(100));
        let channel = v["message"].as_str().and_then(|m| m.rsplit(' ').next()).and_then(|n| n.parse::<u64>().ok());
        if let Some((id, _, c)) = subs.iter().find(|(_, _, c)| Some(*c) == channel) {
            send(ws, *id, *c);
        }
        return;
    }
    if v["op"] != "advertise" {
        return;
    }
    for c in v["channels"].as_array().unwrap() {
        let topic = c["topic"].as_str().unwrap_or("");
        let channel = c["id"].as_u64().unwrap_or(0);
        if topics.contains(&topic) && !subs.iter().any(|(_, t, _)| t == topic) {
            let id = subs.len() as u32 + 1;
            send(ws, id, channel);
            subs.push((id, topic.to_string(), channel));
        }
    }
}

#[test]
fn the_live_view_of_a_simulation_shows_the_robot_and_the_map() {
    let _x = exclusive();
    require_binaries();
    let port = free_port();
    let loadgen = hybridnav_harness::default_bin_dir().join("loadgen");
    let dir = tempfile::tempdir().unwrap();
    let mut sim = std::process::Command::new(&loadgen)
        .current_dir(root())
        .args(["sim", "--map", "loadgen/maps/barn-dev/barn_241.yaml", "--method", "q-rules", "--episodes", "1"])
        .args(["--scenario", "dynamic", "--realtime", "--timeout-s", "12", "--seed", "5"])
        .arg("--viz")
        .arg(format!("127.0.0.1:{port}"))
        .arg("--report-json")
        .arg(dir.path().join("report.json"))
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut ws = connect(port, Duration::from_secs(60));
    let topics = ["/sim/map", "/sim/pose", "/sim/scan", "/tf"];
    let mut subs = Vec::new();
    let mut got: std::collections::HashMap<String, Vec<serde_json::Value>> = Default::default();
    let end = Instant::now() + Duration::from_secs(60);
    let enough = |g: &std::collections::HashMap<String, Vec<serde_json::Value>>| {
        topics.iter().all(|t| g.get(*t).map_or(0, Vec::len) >= if *t == "/sim/map" { 1 } else { 3 })
    };
    let mut closed = None;
    while !enough(&got) && Instant::now() < end {
        match read(&mut ws) {
            Err(e) => {
                closed = Some(e.to_string());
                break;
            }
            Ok(Some(Ws::Text(t))) => subscribe_advertised(&mut ws, &t, &topics, &mut subs),
            Ok(Some(Ws::Binary(b))) => {
                let id = u32::from_le_bytes(b[1..5].try_into().unwrap());
                if let Some((_, topic, _)) = subs.iter().find(|(i, _, _)| *i == id) {
                    got.entry(topic.clone()).or_default().push(serde_json::from_slice(&b[13..]).unwrap());
                }
            }
            _ => {}
        }
    }
    // Let the run end on its own (a killed loadgen would leave its services
    // running on a pty the next test may be given).
    let done = Instant::now() + Duration::from_secs(60);
    while sim.try_wait().ok().flatten().is_none() && Instant::now() < done {
        std::thread::sleep(Duration::from_millis(100));
    }
    if sim.try_wait().ok().flatten().is_none() {
        let _ = sim.kill();
        let _ = sim.wait();
    }
    let counts: Vec<(&str, usize)> = topics.iter().map(|t| (*t, got.get(*t).map_or(0, Vec::len))).collect();
    assert!(enough(&got), "received {counts:?}; subscribed {subs:?}; socket closed: {closed:?}");
    // The map is barn_241's grid; the robot moves on it.
    let map = &got["/sim/map"][0];
    assert_eq!((map["column_count"].as_u64(), map["frame_id"].as_str()), (Some(90), Some("map")), "{}", map["pose"]);
    let ys: Vec<f64> = got["/sim/pose"].iter().filter_map(|p| p["pose"]["position"]["y"].as_f64()).collect();
    assert!(ys.iter().all(|y| (2.0..17.0).contains(y)), "{ys:?}");
    assert_eq!(got["/sim/scan"][0]["ranges"].as_array().map(Vec::len), Some(3));
}
