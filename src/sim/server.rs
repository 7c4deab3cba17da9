//! The real-time server: a [`SimRig`] served on transports (in-memory pipes, pty masters)
//! by a thread of its own, stepped every [`SERVER_PERIOD`] at the wall clock's pace.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::rig::SimRig;
use crate::link::protocol::Address;
use crate::link::transport::Transport;

/// A [`SimRig`] served in real time on a transport by a thread of its own. The rig stays
/// reachable through [`SimServer::rig`] for the operator's actions and fault injection.
pub struct SimServer {
    rig: Arc<Mutex<SimRig>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

/// A transport and the nodes wired to it (`None`: every node).
pub type WiredPort = (Box<dyn Transport>, Option<Vec<Address>>);

/// How often the server steps the rig, s: the control period of the simulated winches.
pub const SERVER_PERIOD: Duration = Duration::from_millis(2);

impl SimServer {
    pub fn spawn<T: Transport + 'static>(rig: SimRig, transport: T) -> SimServer {
        SimServer::spawn_shared(Arc::new(Mutex::new(rig)), transport)
    }

    /// Serve a rig that may outlive this server: a port that vanishes and comes back on a
    /// new transport, with the controllers still powered.
    pub fn spawn_shared<T: Transport + 'static>(
        rig: Arc<Mutex<SimRig>>,
        transport: T,
    ) -> SimServer {
        SimServer::spawn_ports(rig, vec![(Box::new(transport), None)])
    }

    /// Serve a rig on several ports: each transport is wired to the listed nodes (`None`:
    /// all), which hear only that port and answer only on it.
    pub fn spawn_ports(rig: Arc<Mutex<SimRig>>, ports: Vec<WiredPort>) -> SimServer {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let rig = Arc::clone(&rig);
            let stop = Arc::clone(&stop);
            std::thread::spawn(move || {
                let (mut transports, wiring): (Vec<_>, Vec<_>) = ports.into_iter().unzip();
                let poll = SERVER_PERIOD / u32::try_from(transports.len().max(1)).unwrap_or(1);
                let mut buf = [0u8; 4096];
                let mut last = Instant::now();
                while !stop.load(Ordering::Relaxed) {
                    for (k, transport) in transports.iter_mut().enumerate() {
                        let n = match transport.read(&mut buf, poll) {
                            Ok(n) => n,
                            // No peer (a pty whose host went away): wait and go on serving.
                            Err(_) => {
                                std::thread::sleep(poll);
                                0
                            }
                        };
                        if n > 0 {
                            lock(&rig).receive_on(k, &buf[..n], wiring[k].as_deref());
                        }
                    }
                    let out = {
                        let mut rig = lock(&rig);
                        let now = Instant::now();
                        rig.step(now.duration_since(last).as_secs_f64());
                        last = now;
                        rig.take_output_split(&wiring)
                    };
                    for (transport, bytes) in transports.iter_mut().zip(out) {
                        if !bytes.is_empty() {
                            let _ = transport.write_all(&bytes);
                        }
                    }
                }
            })
        };
        SimServer {
            rig,
            stop,
            thread: Some(thread),
        }
    }

    /// The rig, locked: for the simulated operator and fault injection.
    pub fn rig(&self) -> MutexGuard<'_, SimRig> {
        lock(&self.rig)
    }

    /// The rig, shared: see [`SimServer::spawn_shared`].
    pub fn shared_rig(&self) -> Arc<Mutex<SimRig>> {
        Arc::clone(&self.rig)
    }

    /// Stop serving and wait for the thread; drops the transport.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for SimServer {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panic in another holder cannot leave the rig half-updated in a way that matters
    // more than stopping would.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// A server's thread and its stop flag: told to stop and joined when dropped (the ODrive and
/// moteus servers').
pub(super) struct ServerThread {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl ServerThread {
    /// Run `serve` on a thread of its own; it returns once the flag it is given is set.
    pub(super) fn spawn(serve: impl FnOnce(Arc<AtomicBool>) + Send + 'static) -> ServerThread {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = Arc::clone(&stop);
        ServerThread {
            stop,
            thread: Some(std::thread::spawn(move || serve(flag))),
        }
    }
}

impl Drop for ServerThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
