//! Byte transports under the link: an in-memory pipe pair (the in-process simulator), serial
//! ports (the `serialport` crate, without libudev) and pseudo-terminal pairs (tests and
//! `wirecal sim --pty`).

use std::path::{Path, PathBuf};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::time::Duration;

use serialport::SerialPort;

/// Why a transport stopped working. The link reports it and, for a port that has a path,
/// reopens it until it comes back.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct TransportError(pub String);

/// A full-duplex byte stream to one or more nodes.
pub trait Transport: Send {
    /// Read what has arrived into `buf`, waiting at most `timeout` for the first byte.
    /// `Ok(0)` means nothing arrived in time.
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError>;
    /// Write all of `bytes`.
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError>;
    /// A name for messages: the port path, or `pipe`.
    fn name(&self) -> String;
}

impl Transport for Box<dyn Transport> {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        (**self).read(buf, timeout)
    }
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        (**self).write_all(bytes)
    }
    fn name(&self) -> String {
        (**self).name()
    }
}

// ---------------------------------------------------------------------------------------------
// In-memory pipe
// ---------------------------------------------------------------------------------------------

/// One end of an in-memory byte pipe; see [`pipe_pair`]. Dropping one end makes the other
/// end's reads and writes fail, as a vanished port would.
pub struct PipeEnd {
    tx: Sender<Vec<u8>>,
    rx: Receiver<Vec<u8>>,
    pending: Vec<u8>,
}

/// Two connected pipe ends: bytes written to one are read from the other.
pub fn pipe_pair() -> (PipeEnd, PipeEnd) {
    let (a_tx, b_rx) = mpsc::channel();
    let (b_tx, a_rx) = mpsc::channel();
    (
        PipeEnd {
            tx: a_tx,
            rx: a_rx,
            pending: Vec::new(),
        },
        PipeEnd {
            tx: b_tx,
            rx: b_rx,
            pending: Vec::new(),
        },
    )
}

impl Transport for PipeEnd {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        if self.pending.is_empty() {
            match self.rx.recv_timeout(timeout) {
                Ok(chunk) => self.pending = chunk,
                Err(RecvTimeoutError::Timeout) => return Ok(0),
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(TransportError("pipe closed by the other end".into()));
                }
            }
        }
        while let Ok(chunk) = self.rx.try_recv() {
            self.pending.extend_from_slice(&chunk);
        }
        let n = self.pending.len().min(buf.len());
        buf[..n].copy_from_slice(&self.pending[..n]);
        self.pending.drain(..n);
        Ok(n)
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.tx
            .send(bytes.to_vec())
            .map_err(|_| TransportError("pipe closed by the other end".into()))
    }

    fn name(&self) -> String {
        "pipe".into()
    }
}

// ---------------------------------------------------------------------------------------------
// Serial ports
// ---------------------------------------------------------------------------------------------

/// How to open a serial port.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SerialConfig {
    /// Device path, e.g. `/dev/ttyUSB0`, `/dev/serial/by-id/...` or a pty slave.
    pub path: PathBuf,
    pub baud: u32,
    /// How long one write may block before the port counts as lost.
    pub write_timeout: Duration,
}

impl SerialConfig {
    pub fn new(path: impl Into<PathBuf>, baud: u32) -> SerialConfig {
        SerialConfig {
            path: path.into(),
            baud,
            write_timeout: Duration::from_millis(500),
        }
    }
}

/// A serial port (or a pty end) as a [`Transport`].
pub struct SerialTransport {
    port: Box<dyn SerialPort>,
    name: String,
    write_timeout: Duration,
}

impl SerialTransport {
    /// Open the port at `config.path`, 8N1, no flow control, raw mode.
    pub fn open(config: &SerialConfig) -> Result<SerialTransport, TransportError> {
        let path = config.path.to_string_lossy().into_owned();
        let port = serialport::new(path.clone(), config.baud)
            .timeout(config.write_timeout)
            .open()
            .map_err(|e| TransportError(format!("{path}: {e}")))?;
        Ok(SerialTransport {
            port,
            name: path,
            write_timeout: config.write_timeout,
        })
    }

    fn from_port(port: Box<dyn SerialPort>, name: String) -> SerialTransport {
        SerialTransport {
            port,
            name,
            write_timeout: Duration::from_millis(500),
        }
    }
}

impl Transport for SerialTransport {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        // A zero timeout would turn the poll into a busy loop.
        let timeout = timeout.max(Duration::from_millis(1));
        self.port
            .set_timeout(timeout)
            .map_err(|e| TransportError(format!("{}: {e}", self.name)))?;
        match std::io::Read::read(&mut self.port, buf) {
            Ok(0) => Err(TransportError(format!("{}: end of file", self.name))),
            Ok(n) => Ok(n),
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => Ok(0),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => Ok(0),
            Err(e) => Err(TransportError(format!("{}: {e}", self.name))),
        }
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        let _ = self.port.set_timeout(self.write_timeout);
        std::io::Write::write_all(&mut self.port, bytes)
            .map_err(|e| TransportError(format!("{}: {e}", self.name)))
    }

    fn name(&self) -> String {
        self.name.clone()
    }
}

// ---------------------------------------------------------------------------------------------
// Pseudo-terminals
// ---------------------------------------------------------------------------------------------

/// A pseudo-terminal pair: the simulator serves on the master, the host opens the slave's
/// path like any serial port.
///
/// Built on `serialport::TTYPort::pair`, which already does `posix_openpt`, `grantpt`,
/// `unlockpt`, `ptsname_r` and puts the slave in raw mode (`cfmakeraw`: no echo, no line
/// editing, no CR/LF translation). That is the leanest choice: no dependency beyond the
/// serial backend's own, and no `unsafe` here.
///
/// The pair keeps its own slave descriptor open for its whole life, so the master keeps
/// working while no host has the slave open (it would read end-of-file otherwise) and a host
/// can close and reopen the slave. Dropping the pair makes the slave vanish: the host's reads
/// fail, as when a USB adapter is pulled.
pub struct Pty {
    master: SerialTransport,
    _slave: Box<dyn SerialPort>,
    path: PathBuf,
}

impl Pty {
    pub fn open() -> Result<Pty, TransportError> {
        let (master, slave) = serialport::TTYPort::pair()
            .map_err(|e| TransportError(format!("cannot open a pseudo-terminal: {e}")))?;
        let path = slave
            .name()
            .map(PathBuf::from)
            .ok_or_else(|| TransportError("pseudo-terminal without a slave name".into()))?;
        Ok(Pty {
            master: SerialTransport::from_port(Box::new(master), "pty master".into()),
            _slave: Box::new(slave),
            path,
        })
    }

    /// The slave's device path, e.g. `/dev/pts/7`: what the host opens.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Split into the master transport and a guard that keeps the slave alive.
    pub fn into_parts(self) -> (SerialTransport, PtyGuard) {
        (
            self.master,
            PtyGuard {
                _slave: self._slave,
                path: self.path,
            },
        )
    }
}

/// Keeps a pty's slave open; dropping it (with the master) makes the port vanish.
pub struct PtyGuard {
    _slave: Box<dyn SerialPort>,
    path: PathBuf,
}

impl PtyGuard {
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Transport for Pty {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        self.master.read(buf, timeout)
    }
    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        self.master.write_all(bytes)
    }
    fn name(&self) -> String {
        self.path.display().to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pipe_carries_bytes_and_reports_a_closed_end() {
        let (mut a, mut b) = pipe_pair();
        a.write_all(b"hello").unwrap();
        a.write_all(b" world").unwrap();
        let mut buf = [0u8; 64];
        let n = b.read(&mut buf, Duration::from_secs(1)).unwrap();
        assert_eq!(&buf[..n], b"hello world");
        assert_eq!(b.read(&mut buf, Duration::from_millis(1)), Ok(0));
        drop(a);
        assert!(b.read(&mut buf, Duration::from_millis(1)).is_err());
    }

    #[test]
    fn pty_pair_is_raw_and_carries_bytes_both_ways() {
        let pty = Pty::open().unwrap();
        let path = pty.path().to_owned();
        let (mut master, _guard) = pty.into_parts();
        let mut host = SerialTransport::open(&SerialConfig::new(&path, 115_200)).unwrap();
        // Raw: a CR survives, nothing is echoed back.
        host.write_all(b"$1\r\n").unwrap();
        let mut buf = [0u8; 64];
        let mut got = Vec::new();
        while got.len() < 4 {
            let n = master.read(&mut buf, Duration::from_secs(5)).unwrap();
            assert!(n > 0, "nothing arrived");
            got.extend_from_slice(&buf[..n]);
        }
        assert_eq!(got, b"$1\r\n");
        assert_eq!(host.read(&mut buf, Duration::from_millis(20)), Ok(0));
        master.write_all(b"back\n").unwrap();
        let n = host.read(&mut buf, Duration::from_secs(5)).unwrap();
        assert_eq!(&buf[..n], b"back\n");
    }
}
