//! The tokio drivers around [`Core`]: they move bytes between real endpoints and the core and
//! run its timers; they make no decisions.
//!
//! - serial: opens the DWM1001 port (or anything that opens to an `AsyncRead + AsyncWrite`),
//!   reconnects with exponential backoff, timestamps every read;
//! - MAVLink: a UDP socket (`udpin` replies to the last sender, `udpout` sends to a fixed
//!   peer), a TCP client that reconnects with backoff, or a serial TELEM port, moved as whole
//!   datagrams or chunks;
//! - planner: each request runs on the rayon pool and answers through a oneshot channel, so
//!   the setpoint timer, fusion and MAVLink I/O never wait for it;
//! - state: snapshots are written atomically on a blocking thread, the latest one winning;
//! - flight log: one JSON line per core record;
//! - systemd: READY once the endpoints are open, WATCHDOG from the main loop only.

use super::core::{Core, Output};
use super::state::{self, Snapshot};
use crate::daemon::clock::Clock;
use crate::mav::link::Address;
use crate::planner;
use crate::record::Record;
use crate::record::writer::FlightWriters;
use std::future::Future;
use std::io;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::UdpSocket;
use tokio::sync::{mpsc, oneshot, watch};
use tokio::time::Instant;

/// A byte stream the serial driver can use.
pub trait SerialIo: AsyncRead + AsyncWrite + Unpin + Send + 'static {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send + 'static> SerialIo for T {}

/// Opens the serial endpoint (again, after a failure).
pub type SerialOpener =
    Box<dyn FnMut() -> Pin<Box<dyn Future<Output = io::Result<Box<dyn SerialIo>>> + Send>> + Send>;

/// The DWM1001 port at 115200 8N1, no flow control.
pub fn serial_port_opener(port: String, baud: u32) -> SerialOpener {
    Box::new(move || {
        let port = port.clone();
        Box::pin(async move {
            use tokio_serial::SerialPortBuilderExt;
            let s = tokio_serial::new(&port, baud)
                .data_bits(tokio_serial::DataBits::Eight)
                .parity(tokio_serial::Parity::None)
                .stop_bits(tokio_serial::StopBits::One)
                .flow_control(tokio_serial::FlowControl::None)
                .open_native_async()
                .map_err(|e| io::Error::other(format!("{port}: {e}")))?;
            Ok(Box::new(s) as Box<dyn SerialIo>)
        })
    })
}

/// Where the daemon writes.
#[derive(Debug, Clone)]
pub struct Sinks {
    /// The state file.
    pub state_file: PathBuf,
    /// The flight log (JSON lines), if any.
    pub flight_log: Option<PathBuf>,
    /// The MAVLink telemetry log of all traffic both ways, if any: records of an 8-byte
    /// big-endian Unix time in microseconds, then the raw frame (QGroundControl, MAVProxy,
    /// Mission Planner and pymavlink read it).
    pub tlog: Option<PathBuf>,
    /// The flight record again as MCAP (one channel per record kind, JSON messages), if any.
    pub mcap: Option<PathBuf>,
    /// Send READY/WATCHDOG to systemd.
    pub notify_systemd: bool,
}

/// Driver settings.
#[derive(Debug, Clone)]
pub struct DriverSettings {
    /// MAVLink endpoint.
    pub mavlink: Address,
    /// First reconnect delay, seconds.
    pub reconnect_initial_s: f64,
    /// Longest reconnect delay, seconds.
    pub reconnect_max_s: f64,
    /// The core's clock: the wall clock on a drone; in SITL one clock shared with the
    /// simulated endpoints, faster than real time and pausing when the machine pauses.
    pub clock: Arc<Clock>,
}

enum SerialEvent {
    Up(mpsc::UnboundedSender<Vec<u8>>),
    /// The bytes and the core time they were read at.
    Data(Vec<u8>, f64),
    Down(String),
}

async fn serial_task(
    clock: Arc<Clock>,
    mut open: SerialOpener,
    tx: mpsc::UnboundedSender<SerialEvent>,
    initial: Duration,
    max: Duration,
) {
    let mut backoff = initial;
    loop {
        match open().await {
            Ok(port) => {
                backoff = initial;
                let (mut rd, mut wr) = tokio::io::split(port);
                let (wtx, mut wrx) = mpsc::unbounded_channel::<Vec<u8>>();
                if tx.send(SerialEvent::Up(wtx)).is_err() {
                    return;
                }
                let writer = async {
                    while let Some(b) = wrx.recv().await {
                        wr.write_all(&b).await?;
                        wr.flush().await?;
                    }
                    Ok::<(), io::Error>(())
                };
                let reader = async {
                    let mut buf = vec![0u8; 4096];
                    loop {
                        let n = rd.read(&mut buf).await?;
                        if n == 0 {
                            return Err(io::Error::new(
                                io::ErrorKind::UnexpectedEof,
                                "port closed",
                            ));
                        }
                        if tx
                            .send(SerialEvent::Data(buf[..n].to_vec(), clock.now()))
                            .is_err()
                        {
                            return Ok(());
                        }
                    }
                };
                let why = tokio::select! {
                    r = reader => r.err().map(|e| e.to_string()).unwrap_or_default(),
                    r = writer => r.err().map(|e| e.to_string()).unwrap_or_else(|| "writer closed".into()),
                };
                if tx.send(SerialEvent::Down(why)).is_err() {
                    return;
                }
            }
            Err(e) => {
                if tx.send(SerialEvent::Down(e.to_string())).is_err() {
                    return;
                }
            }
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(max);
    }
}

pub(super) enum Mav {
    Udp {
        sock: UdpSocket,
        peer: Option<std::net::SocketAddr>,
        /// `udpout`: the peer never changes.
        fixed: bool,
    },
    Stream {
        rx: mpsc::UnboundedReceiver<Vec<u8>>,
        tx: mpsc::UnboundedSender<Vec<u8>>,
    },
}

pub(super) async fn open_mavlink(addr: &Address) -> io::Result<Mav> {
    match addr {
        Address::UdpIn(a) => Ok(Mav::Udp {
            sock: UdpSocket::bind(a).await?,
            peer: None,
            fixed: false,
        }),
        Address::UdpOut(a) => {
            let local: std::net::SocketAddr = if a.is_ipv6() {
                "[::]:0".parse().expect("literal")
            } else {
                "0.0.0.0:0".parse().expect("literal")
            };
            Ok(Mav::Udp {
                sock: UdpSocket::bind(local).await?,
                peer: Some(*a),
                fixed: true,
            })
        }
        Address::TcpOut(a) => Ok(tcp_mav(a.clone())),
        Address::Serial { device, baud } => {
            let s = (serial_port_opener(device.clone(), *baud))().await?;
            Ok(stream_mav(s))
        }
    }
}

/// First wait before a TCP reconnect; it doubles up to [`TCP_RETRY_MAX`].
const TCP_RETRY_FIRST: Duration = Duration::from_millis(100);
const TCP_RETRY_MAX: Duration = Duration::from_secs(2);

/// A TCP client to `addr` (mavlink-router's or an autopilot SITL's TCP server) that connects,
/// and reconnects after the peer closes or the connection fails, with backoff; it never ends
/// the daemon. Frames the core sends while disconnected are dropped (stale by the time a
/// connection is back); the core's heartbeat watch sees the silence.
fn tcp_mav(addr: String) -> Mav {
    let (in_tx, in_rx) = mpsc::unbounded_channel();
    let (out_tx, mut out_rx) = mpsc::unbounded_channel::<Vec<u8>>();
    tokio::spawn(async move {
        let mut backoff = TCP_RETRY_FIRST;
        let mut failures = 0u32;
        loop {
            match tokio::net::TcpStream::connect(&addr).await {
                Ok(s) => {
                    let _ = s.set_nodelay(true);
                    tracing::info!(%addr, "MAVLink TCP connected");
                    backoff = TCP_RETRY_FIRST;
                    failures = 0;
                    while out_rx.try_recv().is_ok() {}
                    let (mut rd, mut wr) = s.into_split();
                    let mut buf = vec![0u8; 4096];
                    let why = loop {
                        tokio::select! {
                            r = rd.read(&mut buf) => match r {
                                Ok(0) => break "closed by the peer".to_string(),
                                Ok(n) => {
                                    if in_tx.send(buf[..n].to_vec()).is_err() {
                                        return;
                                    }
                                }
                                Err(e) => break e.to_string(),
                            },
                            b = out_rx.recv() => match b {
                                Some(b) => {
                                    if let Err(e) = wr.write_all(&b).await {
                                        break e.to_string();
                                    }
                                }
                                None => return,
                            },
                        }
                    };
                    tracing::warn!(%addr, "MAVLink TCP connection lost ({why}); reconnecting");
                }
                Err(e) => {
                    failures += 1;
                    if failures == 1 {
                        tracing::warn!(%addr, "MAVLink TCP connect: {e}; retrying");
                    } else {
                        tracing::debug!(%addr, failures, "MAVLink TCP connect: {e}");
                    }
                }
            }
            let until = Instant::now() + backoff;
            loop {
                tokio::select! {
                    _ = tokio::time::sleep_until(until) => break,
                    b = out_rx.recv() => if b.is_none() { return },
                }
            }
            backoff = (backoff * 2).min(TCP_RETRY_MAX);
        }
    });
    Mav::Stream {
        rx: in_rx,
        tx: out_tx,
    }
}

fn stream_mav(s: Box<dyn SerialIo>) -> Mav {
    let (mut rd, mut wr) = tokio::io::split(s);
    let (in_tx, in_rx) = mpsc::unbounded_channel();
    let (out_tx, mut out_rx) = mpsc::unbounded_channel::<Vec<u8>>();
    tokio::spawn(async move {
        let mut buf = vec![0u8; 4096];
        while let Ok(n) = rd.read(&mut buf).await {
            if n == 0 || in_tx.send(buf[..n].to_vec()).is_err() {
                break;
            }
        }
    });
    tokio::spawn(async move {
        while let Some(b) = out_rx.recv().await {
            if wr.write_all(&b).await.is_err() {
                break;
            }
        }
    });
    Mav::Stream {
        rx: in_rx,
        tx: out_tx,
    }
}

fn log_record(r: &Record) {
    match r {
        Record::Fix { .. }
        | Record::Ranges { .. }
        | Record::Setpoint { .. }
        | Record::Anchors { .. }
        | Record::PlanRequest { .. } => tracing::trace!(record = ?r),
        Record::Failsafe { what, .. } => tracing::warn!(failsafe = %what),
        Record::SerialInput { what, .. } => tracing::warn!(serial = %what),
        Record::MavlinkInput { what, .. } => tracing::warn!(mavlink = %what),
        Record::NoFix { reason, .. } => tracing::debug!(no_fix = %reason),
        Record::PlanResult {
            id,
            latency_ms,
            outcome,
            ..
        } => {
            tracing::info!(plan = id, latency_ms = format!("{latency_ms:.1}"), %outcome, "plan done")
        }
        Record::Mission { event } => tracing::info!(event = ?event, "mission"),
        Record::Serial {
            connected, gap_s, ..
        } => tracing::info!(connected, gap_s = ?gap_s, "serial"),
        Record::Link { what, .. } => tracing::info!(link = %what),
        Record::HeightAssumed { height_m, .. } => tracing::info!(
            height_m,
            "no height from the autopilot yet: ranges projected with the flight height"
        ),
        Record::Airborne { height_m, .. } => tracing::info!(height_m, "airborne"),
        Record::DropFailed { id, detail, .. } => tracing::warn!(%id, %detail, "drop failed"),
        Record::BecameAnchor { id, x, y, .. } => tracing::info!(?id, x, y, "became an anchor"),
        Record::PathDownloaded {
            items,
            waypoints,
            skipped,
            origin_source,
            ..
        } => {
            tracing::info!(items, waypoints = ?waypoints, origin = %origin_source, "path downloaded from the autopilot");
            for w in skipped {
                tracing::warn!("mission {w}");
            }
        }
        Record::MissionChanged { what, .. } => {
            tracing::warn!(%what, "autopilot mission changed; ignored")
        }
        Record::Start { seed, resumed, .. } => {
            tracing::info!(seed, resumed, "flight record started")
        }
    }
}

/// Run the daemon until `shutdown` resolves. Returns the last snapshot written.
pub async fn run(
    mut core: Core,
    serial: SerialOpener,
    drivers: DriverSettings,
    sinks: Sinks,
    shutdown: impl Future<Output = ()>,
) -> io::Result<Option<Snapshot>> {
    let clock = drivers.clock.clone();
    let mut mav = open_mavlink(&drivers.mavlink).await.map_err(|e| {
        io::Error::new(
            e.kind(),
            format!("mavlink endpoint {:?}: {e}", drivers.mavlink),
        )
    })?;
    let (serial_tx, mut serial_rx) = mpsc::unbounded_channel();
    let serial_handle = tokio::spawn(serial_task(
        clock.clone(),
        serial,
        serial_tx,
        Duration::from_secs_f64(drivers.reconnect_initial_s),
        Duration::from_secs_f64(drivers.reconnect_max_s),
    ));
    let (plan_tx, mut plan_rx) = mpsc::unbounded_channel::<(u64, planner::PlanOutcome)>();
    // State writer: the latest snapshot wins; writes happen off the event loop.
    let (state_tx, mut state_rx) = watch::channel::<Option<Snapshot>>(None);
    let state_file = sinks.state_file.clone();
    let writer = tokio::spawn(async move {
        let mut last = None;
        while state_rx.changed().await.is_ok() {
            let snap = state_rx.borrow_and_update().clone();
            if let Some(s) = snap {
                let path = state_file.clone();
                let s2 = s.clone();
                match tokio::task::spawn_blocking(move || state::write_atomic(&path, &s2)).await {
                    Ok(Ok(())) => last = Some(s),
                    Ok(Err(e)) => tracing::error!("writing {}: {e}", state_file.display()),
                    Err(e) => tracing::error!("state writer: {e}"),
                }
            }
        }
        last
    });
    // The logs are written on their own thread: a disk busy with the state file's fsync must
    // never hold up the setpoint stream.
    let logs = LogWriter::start(&sinks)?;
    if sinks.notify_systemd {
        let _ = sd_notify::notify(&[sd_notify::NotifyState::Ready]);
    }
    let watchdog = if sinks.notify_systemd {
        sd_notify::watchdog_enabled().map(|d| d / 2)
    } else {
        None
    };
    let mut next_watchdog = Instant::now();
    let mut serial_out: Option<mpsc::UnboundedSender<Vec<u8>>> = None;
    let mut buf = vec![0u8; 65536];
    let mut stopping = false;
    tokio::pin!(shutdown);
    loop {
        // Outputs first: everything the last input produced leaves before the next wait.
        while let Some(o) = core.poll_output() {
            match o {
                Output::Serial(b) => {
                    if let Some(tx) = &serial_out {
                        let _ = tx.send(b);
                    }
                }
                Output::Received(b) => logs.tlog(b.clone()),
                Output::Mavlink(b) => {
                    logs.tlog(b.clone());
                    send_mav(&mut mav, b);
                }
                Output::Plan { id, request } => {
                    let (tx, rx) = oneshot::channel();
                    rayon::spawn(move || {
                        let _ = tx.send(planner::plan(&request));
                    });
                    let ptx = plan_tx.clone();
                    tokio::spawn(async move {
                        if let Ok(out) = rx.await {
                            let _ = ptx.send((id, out));
                        }
                    });
                }
                Output::Persist(s) => {
                    let _ = state_tx.send(Some(*s));
                }
                Output::Record(r) => {
                    log_record(&r);
                    logs.record(r);
                }
            }
        }
        // Flushed every turn of the loop: a SIGKILL loses at most what one turn produced.
        logs.flush();
        if stopping {
            break;
        }
        if let Some(period) = watchdog {
            if Instant::now() >= next_watchdog {
                let _ = sd_notify::notify(&[sd_notify::NotifyState::Watchdog]);
                next_watchdog = Instant::now() + period;
            }
        }
        let due = core.poll_timeout();
        let deadline = if due.is_finite() {
            Instant::from_std(clock.deadline(due))
        } else {
            Instant::now() + Duration::from_secs(3600)
        };
        let deadline = match watchdog {
            Some(_) => deadline.min(next_watchdog),
            None => deadline,
        };
        tokio::select! {
            biased;
            // One more turn writes out what the core still held back.
            _ = &mut shutdown, if !stopping => {
                core.flush_state();
                stopping = true;
            }
            ev = serial_rx.recv() => match ev {
                Some(SerialEvent::Up(tx)) => {
                    serial_out = Some(tx);
                    core.serial_connected(clock.now());
                }
                Some(SerialEvent::Data(b, at)) => core.handle_serial(at, &b),
                Some(SerialEvent::Down(why)) => {
                    if serial_out.take().is_some() {
                        tracing::warn!("serial port lost: {why}");
                    } else {
                        tracing::debug!("serial port not open: {why}");
                    }
                    core.serial_disconnected(clock.now());
                }
                None => break,
            },
            r = recv_mav(&mut mav, &mut buf) => match r {
                Ok(Some(n)) => {
                    core.handle_datagram(clock.now(), &buf[..n]);
                }
                Ok(None) => {}
                Err(e) if matches!(mav, Mav::Stream { .. }) => return Err(e),
                // UDP: an ICMP port-unreachable from a peer not yet up; keep listening.
                Err(e) => tracing::debug!("mavlink receive: {e}"),
            },
            Some((id, out)) = plan_rx.recv() => core.handle_plan(clock.now(), id, out),
            _ = tokio::time::sleep_until(deadline) => core.handle_timeout(clock.now()),
        }
    }
    logs.finish()?;
    serial_handle.abort();
    drop(state_tx);
    let last = writer.await.unwrap_or(None);
    Ok(last)
}

enum LogItem {
    /// A record and its Unix time in nanoseconds: serialised on the writer thread.
    Record(Box<Record>, u64),
    Tlog(Vec<u8>, u64),
    Flush,
}

/// The flight record (JSON lines and MCAP) and the .tlog, written by a thread of their own.
struct LogWriter {
    tx: Option<std::sync::mpsc::Sender<LogItem>>,
    thread: Option<std::thread::JoinHandle<io::Result<()>>>,
}

impl LogWriter {
    fn start(sinks: &Sinks) -> io::Result<Self> {
        let mcap = match &sinks.mcap {
            Some(p) => Some(open_append(&fresh_path(p))?),
            None => None,
        };
        let mut files = FlightWriters::new(
            sinks.flight_log.as_deref().map(open_append).transpose()?,
            mcap,
            sinks.tlog.as_deref().map(open_append).transpose()?,
        )?;
        let (tx, rx) = std::sync::mpsc::channel::<LogItem>();
        let thread = std::thread::Builder::new()
            .name("ganpd-logs".into())
            .spawn(move || -> io::Result<()> {
                for item in rx {
                    match item {
                        LogItem::Record(r, ns) => files.record(&r, ns)?,
                        LogItem::Tlog(frame, us) => files.tlog(&frame, us)?,
                        LogItem::Flush => files.flush()?,
                    }
                }
                files.finish()
            })?;
        Ok(Self {
            tx: Some(tx),
            thread: Some(thread),
        })
    }

    fn now_ns() -> u64 {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0)
    }

    fn send(&self, item: LogItem) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(item);
        }
    }

    fn record(&self, r: Record) {
        self.send(LogItem::Record(Box::new(r), Self::now_ns()));
    }

    fn tlog(&self, frame: Vec<u8>) {
        self.send(LogItem::Tlog(frame, Self::now_ns() / 1000));
    }

    fn flush(&self) {
        self.send(LogItem::Flush);
    }

    /// Close the channel, let the thread write the MCAP footer, and report its first error.
    fn finish(mut self) -> io::Result<()> {
        self.tx.take();
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(io::Error::other("log writer thread panicked")),
            None => Ok(()),
        }
    }
}

/// `p`, or `p` with `-2`, `-3`, ... before the extension if it exists already: an MCAP file
/// cannot be appended to after an unclean stop (a restart writes its own).
fn fresh_path(p: &std::path::Path) -> PathBuf {
    if !p.exists() {
        return p.to_path_buf();
    }
    let stem = p
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    let ext = p
        .extension()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_default();
    (2..)
        .map(|k| p.with_file_name(format!("{stem}-{k}.{ext}")))
        .find(|c| !c.exists())
        .expect("some suffix is free")
}

/// A log file opened for appending (its directory created), buffered.
fn open_append(p: &std::path::Path) -> io::Result<std::io::BufWriter<std::fs::File>> {
    if let Some(d) = p.parent() {
        std::fs::create_dir_all(d)?;
    }
    let f = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(p)
        .map_err(|e| io::Error::new(e.kind(), format!("{}: {e}", p.display())))?;
    Ok(std::io::BufWriter::new(f))
}

/// Send one frame: to the UDP peer once known (a full socket buffer drops it rather than
/// blocking), or down the stream.
pub(super) fn send_mav(mav: &mut Mav, b: Vec<u8>) {
    match mav {
        Mav::Udp { sock, peer, .. } => {
            if let Some(p) = peer {
                let _ = sock.try_send_to(&b, *p);
            }
        }
        Mav::Stream { tx, .. } => {
            let _ = tx.send(b);
        }
    }
}

pub(super) async fn recv_mav(mav: &mut Mav, buf: &mut [u8]) -> io::Result<Option<usize>> {
    match mav {
        Mav::Udp { sock, peer, fixed } => {
            let (n, from) = sock.recv_from(buf).await?;
            if !*fixed {
                // udpin: reply to the last sender.
                *peer = Some(from);
            }
            Ok(Some(n))
        }
        Mav::Stream { rx, .. } => match rx.recv().await {
            Some(b) => {
                let n = b.len().min(buf.len());
                buf[..n].copy_from_slice(&b[..n]);
                Ok(Some(n))
            }
            None => Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                "mavlink stream closed",
            )),
        },
    }
}
