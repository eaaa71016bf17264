//! `tracker load`: drives N sessions at R frames/s over Zenoh or HTTP and reports the sustained
//! rate, ingest → publish latency and the service's frame accounting.
//!
//! Frames are KITTI-like generated scenes (`synth::boxes`, 1242 × 375, about five objects with
//! clutter), one per session. Latency is measured at the client: from just before a frame is
//! sent to when its track update arrives on Zenoh (`.../out/tracks`), so it includes both
//! transports and the tracker's own compute, which the report gives separately (from the
//! service's `/metrics`). With `--spawn` the command starts `tracker serve` as a child process
//! on the given ports and samples its resident memory.

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use prost::Message;
use serde::Serialize;
use zenoh::qos::CongestionControl;

use crate::synth::boxes::{generate, BoxSceneConfig};
use crate::wire::pb;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LoadTransport {
    Zenoh,
    Http,
}

#[derive(Debug, Args)]
pub struct LoadArgs {
    /// How frames go in (track updates always come back over Zenoh).
    #[arg(long, value_enum, default_value = "zenoh")]
    pub transport: LoadTransport,
    #[arg(long, default_value_t = 64)]
    pub sessions: usize,
    /// Frames per second per session.
    #[arg(long, default_value_t = 30.0)]
    pub rate: f64,
    #[arg(long = "duration-s", default_value_t = 60.0)]
    pub duration_s: f64,
    /// Zenoh endpoint of the service.
    #[arg(long, default_value = "tcp/127.0.0.1:7447")]
    pub zenoh: String,
    /// HTTP address of the service (frames with --transport http; /metrics always).
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub http: String,
    #[arg(long, default_value = "default")]
    pub platform: String,
    /// A Zenoh JSON5 config for the load client's own session (TLS certificates, ...), read
    /// first; mode peer, --zenoh as the connect endpoint and multicast off go on top.
    #[arg(long = "zenoh-config")]
    pub zenoh_config: Option<PathBuf>,
    /// Start `tracker serve` on --http and --zenoh (with --config if given) and stop it after.
    #[arg(long)]
    pub spawn: bool,
    /// Service config for --spawn.
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Default, Serialize)]
pub struct LoadReport {
    pub transport: String,
    pub sessions: usize,
    pub rate_per_session: f64,
    pub duration_s: f64,
    pub frames_sent: u64,
    pub send_rate: f64,
    pub updates_received: u64,
    pub update_rate: f64,
    pub latency_ms_p50: f64,
    pub latency_ms_p99: f64,
    pub latency_ms_max: f64,
    /// Mean tracker compute per frame in the service, ms.
    pub compute_ms_mean: f64,
    /// The service's own view: the processed frames' age from arrival to publication, p50 and
    /// p99, as the upper bounds of their `tracker_frame_age_seconds` buckets, ms.
    pub service_age_ms_p50: f64,
    pub service_age_ms_p99: f64,
    /// The service's counters over the run (deltas).
    pub received: u64,
    pub processed: u64,
    pub dropped: u64,
    pub dropped_by_reason: Vec<(String, u64)>,
    /// sent == processed + dropped once queues are empty.
    pub accounting_exact: bool,
    /// Resident memory of a spawned service, MiB: before the first frame, a quarter into the
    /// run (sessions made, their rings full), at the end, and the peak.
    pub rss_mib: Option<(f64, f64, f64, f64)>,
}

impl LoadReport {
    pub fn table(&self) -> String {
        let mut out = format!(
            "{} sessions × {} frames/s over {} for {:.0} s\n\
             sent      {} frames ({:.0}/s)\n\
             updates   {} received ({:.0}/s)\n\
             latency   p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms (send → update received; tracker compute mean {:.3} ms)\n\
             in service arrival → publication: p50 ≤ {} ms, p99 ≤ {} ms (age histogram buckets)\n\
             service   received {}, processed {}, dropped {}{} — sent = processed + dropped: {}\n",
            self.sessions,
            self.rate_per_session,
            self.transport,
            self.duration_s,
            self.frames_sent,
            self.send_rate,
            self.updates_received,
            self.update_rate,
            self.latency_ms_p50,
            self.latency_ms_p99,
            self.latency_ms_max,
            self.compute_ms_mean,
            self.service_age_ms_p50,
            self.service_age_ms_p99,
            self.received,
            self.processed,
            self.dropped,
            if self.dropped_by_reason.is_empty() {
                String::new()
            } else {
                format!(
                    " ({})",
                    self.dropped_by_reason
                        .iter()
                        .map(|(r, n)| format!("{r} {n}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            },
            if self.accounting_exact { "yes" } else { "NO" },
        );
        if let Some((start, quarter, end, peak)) = self.rss_mib {
            out.push_str(&format!(
                "memory    service RSS {start:.1} MiB before the first frame, {quarter:.1} MiB a quarter in, {end:.1} MiB at the end, peak {peak:.1} MiB\n"
            ));
        }
        out
    }
}

/// Counters scraped from `/metrics`.
#[derive(Debug, Default, Clone)]
struct Scrape {
    received: u64,
    processed: u64,
    dropped: HashMap<String, u64>,
    queued: u64,
    step_sum_s: f64,
    step_count: u64,
    /// `tracker_frame_age_seconds` buckets: (upper bound s, cumulative count).
    age_buckets: Vec<(f64, u64)>,
}

impl Scrape {
    /// The upper bound of the age-histogram bucket holding quantile `q` of the frames
    /// processed between `before` and `self`, ms (`inf` beyond the last bound).
    fn age_quantile_ms(&self, before: &Scrape, q: f64) -> f64 {
        let delta: Vec<(f64, u64)> = self
            .age_buckets
            .iter()
            .map(|&(le, n)| {
                let was = before
                    .age_buckets
                    .iter()
                    .find(|b| b.0 == le)
                    .map_or(0, |b| b.1);
                (le, n.saturating_sub(was))
            })
            .collect();
        let Some(&(_, total)) = delta.last() else {
            return f64::NAN;
        };
        let wanted = (q * total as f64).ceil() as u64;
        delta
            .iter()
            .find(|&&(_, n)| n >= wanted)
            .map_or(f64::NAN, |&(le, _)| le * 1e3)
    }
}

async fn scrape(client: &reqwest::Client, http: &str) -> Result<Scrape> {
    let text = client
        .get(format!("http://{http}/metrics"))
        .send()
        .await
        .with_context(|| format!("GET http://{http}/metrics"))?
        .text()
        .await?;
    let mut s = Scrape::default();
    for line in text.lines().filter(|l| !l.starts_with('#')) {
        let Some((name, value)) = line.rsplit_once(' ') else {
            continue;
        };
        let v: f64 = value.parse().unwrap_or(0.0);
        if name.starts_with("tracker_frames_received_total") {
            s.received += v as u64;
        } else if name == "tracker_frames_processed_total" {
            s.processed = v as u64;
        } else if let Some(labels) = name.strip_prefix("tracker_frames_dropped_total") {
            let reason = label(labels, "reason").unwrap_or("?");
            *s.dropped.entry(reason.to_string()).or_default() += v as u64;
        } else if name == "tracker_queued_frames" {
            s.queued = v as u64;
        } else if name == "tracker_frame_processing_seconds_sum" {
            s.step_sum_s = v;
        } else if name == "tracker_frame_processing_seconds_count" {
            s.step_count = v as u64;
        } else if let Some(labels) = name.strip_prefix("tracker_frame_age_seconds_bucket") {
            let le = label(labels, "le").unwrap_or("");
            let le = if le == "+Inf" {
                f64::INFINITY
            } else {
                le.parse().unwrap_or(f64::NAN)
            };
            s.age_buckets.push((le, v as u64));
        }
    }
    Ok(s)
}

/// The value of label `name` in a Prometheus label set (`{a="x",name="y"}`).
fn label<'a>(labels: &'a str, name: &str) -> Option<&'a str> {
    labels
        .split(&format!("{name}=\""))
        .nth(1)
        .and_then(|r| r.split('"').next())
}

fn rss_mib(pid: u32) -> Option<f64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()?;
    Some(kb / 1024.0)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

pub fn run(args: &LoadArgs) -> Result<LoadReport> {
    if args.sessions == 0 || !(args.rate > 0.0 && args.rate.is_finite()) {
        bail!("--sessions and --rate must be positive");
    }
    if !(args.duration_s > 0.0 && args.duration_s.is_finite()) {
        bail!("--duration-s must be positive");
    }
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(drive(args))
}

async fn drive(args: &LoadArgs) -> Result<LoadReport> {
    let mut child = None;
    if args.spawn {
        let mut command = tokio::process::Command::new(std::env::current_exe()?);
        command
            .args(["serve", "--http", &args.http, "--zenoh-listen", &args.zenoh])
            .args(["--platform", &args.platform])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .kill_on_drop(true);
        if let Some(c) = &args.config {
            command.arg("--config").arg(c);
        }
        child = Some(command.spawn().context("starting tracker serve")?);
    }
    let client = reqwest::Client::new();
    let started = Instant::now();
    loop {
        if let Ok(r) = client
            .get(format!("http://{}/readyz", args.http))
            .send()
            .await
        {
            if r.status().is_success() {
                break;
            }
        }
        if started.elapsed() > Duration::from_secs(20) {
            bail!("the service at {} is not ready", args.http);
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    let z = |e: zenoh::Error| anyhow::anyhow!("zenoh: {e}");
    let base = match &args.zenoh_config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?,
        None => zenoh::Config::default(),
    };
    let config = crate::service::zenoh::peer_of(base, &args.zenoh)?;
    let session = zenoh::open(config).await.map_err(z)?;
    let connect_started = Instant::now();
    // The service itself (a peer), or a router between the two (a service in client mode).
    while session.info().peers_zid().await.next().is_none()
        && session.info().routers_zid().await.next().is_none()
    {
        if connect_started.elapsed() > Duration::from_secs(10) {
            bail!("no Zenoh peer or router at {}", args.zenoh);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }

    let prefix = format!("tracker/@v1/{}/sessions", args.platform);
    // Send times by session, then sequence number. An update for frame k retires every earlier
    // frame of its session too (those were shed, or their updates already came), so the book
    // stays small however many frames the service drops.
    let sent_at: Arc<Mutex<Vec<BTreeMap<u64, Instant>>>> =
        Arc::new(Mutex::new(vec![BTreeMap::new(); args.sessions]));
    let latencies: Arc<Mutex<Vec<f64>>> = Arc::default();
    // Updates are timed in Zenoh's own thread as they arrive (a callback, not a channel that
    // this process's runtime drains later), so the client's own load adds as little as it can.
    let updates = {
        let (sent_at, latencies) = (sent_at.clone(), latencies.clone());
        session
            .declare_subscriber(format!("{prefix}/*/out/tracks"))
            .callback(move |sample| {
                let now = Instant::now();
                let Ok(u) = pb::TrackUpdate::decode(sample.payload().to_bytes().as_ref()) else {
                    return;
                };
                let Some(index) = u
                    .session
                    .strip_prefix("load_")
                    .and_then(|i| i.parse::<usize>().ok())
                else {
                    return;
                };
                let sent = {
                    let mut books = sent_at.lock().unwrap_or_else(|e| e.into_inner());
                    let Some(book) = books.get_mut(index) else {
                        return;
                    };
                    let sent = book.remove(&u.sequence);
                    *book = book.split_off(&u.sequence);
                    sent
                };
                if let Some(sent) = sent {
                    latencies
                        .lock()
                        .unwrap_or_else(|e| e.into_inner())
                        .push(now.duration_since(sent).as_secs_f64() * 1e3);
                }
            })
            .await
            .map_err(z)?
    };
    // Declarations propagate before the first frame.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let before = scrape(&client, &args.http).await?;
    let pid = child.as_ref().and_then(|c| c.id());
    let rss_start = pid.and_then(rss_mib);

    let frames_per_session = (args.rate * args.duration_s).ceil() as u64;
    let interval = Duration::from_secs_f64(1.0 / args.rate);
    let scene_frames = frames_per_session.min(3000) as u32;
    let mut senders = Vec::new();
    let run_started = Instant::now();
    for index in 0..args.sessions {
        let scene = generate(
            &BoxSceneConfig {
                frames: scene_frames,
                objects: 5,
                ..BoxSceneConfig::default()
            },
            index as u64,
        );
        let frames: Vec<pb::DetectionSet> = scene
            .frames
            .iter()
            .map(|f| pb::DetectionSet {
                detections: f
                    .iter()
                    .map(|d| pb::Detection {
                        bbox: Some(pb::BoundingBox2D {
                            center_x: d.bbox.cx,
                            center_y: d.bbox.cy,
                            size_x: d.bbox.w,
                            size_y: d.bbox.h,
                        }),
                        class_id: "car".into(),
                        score: d.score,
                        covariance: Vec::new(),
                    })
                    .collect(),
            })
            .collect();
        let key = format!("{prefix}/load_{index}/in/frames");
        let publisher = session
            .declare_publisher(key)
            .congestion_control(CongestionControl::Block)
            .encoding(zenoh::bytes::Encoding::APPLICATION_PROTOBUF.with_schema("tracker.v1.Frame"))
            .await
            .map_err(z)?;
        let (client, http, transport, sent_at) = (
            client.clone(),
            args.http.clone(),
            args.transport,
            sent_at.clone(),
        );
        let step_ns = (1e9 / args.rate) as u64;
        senders.push(tokio::spawn(async move {
            let mut tick = tokio::time::interval(interval);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
            // Spread the sessions over one interval.
            tokio::time::sleep(interval.mul_f64(index as f64 / 64.0 % 1.0)).await;
            let mut sent = 0u64;
            for k in 1..=frames_per_session {
                tick.tick().await;
                let message = pb::Frame {
                    session: String::new(),
                    sequence: Some(k),
                    timestamp_ns: Some(k * step_ns),
                    payload: Some(pb::frame::Payload::Detections(
                        frames[((k - 1) % frames.len() as u64) as usize].clone(),
                    )),
                };
                let bytes = message.encode_to_vec();
                sent_at.lock().unwrap_or_else(|e| e.into_inner())[index].insert(k, Instant::now());
                let ok = match transport {
                    LoadTransport::Zenoh => publisher.put(bytes).await.is_ok(),
                    LoadTransport::Http => client
                        .post(format!("http://{http}/v1/sessions/load_{index}/frames"))
                        .header("content-type", "application/protobuf")
                        .body(bytes)
                        .send()
                        .await
                        .is_ok(),
                };
                sent += u64::from(ok);
            }
            sent
        }));
    }
    let mut rss_peak = rss_start.unwrap_or(0.0);
    let mut rss_quarter = None;
    let mut frames_sent = 0;
    let mut pending = senders;
    while !pending.is_empty() {
        tokio::time::sleep(Duration::from_millis(500)).await;
        if let Some(r) = pid.and_then(rss_mib) {
            rss_peak = rss_peak.max(r);
            if rss_quarter.is_none() && run_started.elapsed().as_secs_f64() >= args.duration_s / 4.0
            {
                rss_quarter = Some(r);
            }
        }
        let mut still = Vec::new();
        for h in pending {
            if h.is_finished() {
                frames_sent += h.await?;
            } else {
                still.push(h);
            }
        }
        pending = still;
    }
    let send_elapsed = run_started.elapsed().as_secs_f64();
    // Let the queues empty.
    let mut after = scrape(&client, &args.http).await?;
    let quiet_started = Instant::now();
    loop {
        let total_dropped: u64 =
            after.dropped.values().sum::<u64>() - before.dropped.values().sum::<u64>();
        if after.queued == 0 && after.processed - before.processed + total_dropped >= frames_sent {
            break;
        }
        if quiet_started.elapsed() > Duration::from_secs(10) {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
        after = scrape(&client, &args.http).await?;
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let rss_end = pid.and_then(rss_mib);
    drop(updates);
    let mut lat = latencies.lock().unwrap_or_else(|e| e.into_inner()).clone();
    lat.sort_by(f64::total_cmp);
    let mut dropped_by_reason: Vec<(String, u64)> = after
        .dropped
        .iter()
        .map(|(r, n)| (r.clone(), n - before.dropped.get(r).copied().unwrap_or(0)))
        .filter(|(_, n)| *n > 0)
        .collect();
    dropped_by_reason.sort();
    let dropped: u64 = dropped_by_reason.iter().map(|(_, n)| n).sum();
    let processed = after.processed - before.processed;
    let steps = after.step_count - before.step_count;
    let report = LoadReport {
        transport: format!("{:?}", args.transport).to_lowercase(),
        sessions: args.sessions,
        rate_per_session: args.rate,
        duration_s: send_elapsed,
        frames_sent,
        send_rate: frames_sent as f64 / send_elapsed,
        updates_received: lat.len() as u64,
        update_rate: lat.len() as f64 / send_elapsed,
        latency_ms_p50: percentile(&lat, 0.5),
        latency_ms_p99: percentile(&lat, 0.99),
        latency_ms_max: lat.last().copied().unwrap_or(f64::NAN),
        compute_ms_mean: if steps > 0 {
            (after.step_sum_s - before.step_sum_s) / steps as f64 * 1e3
        } else {
            f64::NAN
        },
        service_age_ms_p50: after.age_quantile_ms(&before, 0.5),
        service_age_ms_p99: after.age_quantile_ms(&before, 0.99),
        received: after.received - before.received,
        processed,
        dropped,
        dropped_by_reason,
        accounting_exact: frames_sent == processed + dropped,
        rss_mib: rss_start.map(|s| {
            let end = rss_end.unwrap_or(f64::NAN);
            (s, rss_quarter.unwrap_or(end), end, rss_peak.max(end))
        }),
    };
    let _ = session.close().await;
    if let Some(mut c) = child {
        if let Some(pid) = c.id() {
            let _ = std::process::Command::new("kill")
                .args(["-TERM", &pid.to_string()])
                .status();
        }
        let _ = tokio::time::timeout(Duration::from_secs(15), c.wait()).await;
    }
    Ok(report)
}
