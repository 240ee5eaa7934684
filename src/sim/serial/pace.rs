//! Offline pacing: an emulator on its device's virtual clock.

use std::io::{self, Read, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use serialport::TTYPort;

use super::super::clock::VirtualClock;
use super::super::sensors::SimMeasurement;
use super::super::world::SimWorld;
use crate::devices::{Clock, DeviceDescription, DeviceError, Producer};
use crate::sample::*;

/// How long an offline source waits for its emulator before giving up (a loaded machine).
const OFFLINE_PATIENCE: Duration = Duration::from_secs(20);

/// Offline pacing of an emulator: the simulated world and the device's virtual clock.
#[derive(Clone)]
pub struct VirtualPace {
    pub world: Arc<SimWorld>,
    pub clock: Arc<VirtualClock>,
}

/// Paces an emulator offline on its device's [`VirtualClock`], as a discrete-event simulation
/// of the serial line: the emulator asks to send its next packet at that packet's arrival
/// instant (true time plus latency) and waits; the host side, once it has read every byte sent
/// so far and asks for more, moves the clock to that instant and lets the packet go. So the
/// real producer reads each packet alone, and the host time it reads from its clock is the
/// packet's arrival time: nothing is re-timed afterwards.
pub struct PaceGate {
    clock: Arc<VirtualClock>,
    state: Mutex<GateState>,
    changed: Condvar,
}

#[derive(Default)]
struct GateState {
    /// The instant (monotonic ns) the emulator waits to send at.
    pending: Option<u64>,
    /// The latest instant let go.
    released: u64,
    /// The host side is gone: the emulator stops waiting.
    closed: bool,
    /// Bytes the emulator has written and the host has read: the host has taken everything
    /// sent when they are equal (the pty's own count lags a write, so it cannot tell).
    written: u64,
    read: u64,
}

impl PaceGate {
    pub fn new(clock: Arc<VirtualClock>) -> Arc<Self> {
        Arc::new(PaceGate { clock, state: Mutex::new(GateState::default()), changed: Condvar::new() })
    }

    /// Emulator side: blocks until the host has taken everything sent before and the clock
    /// stands at `at`.
    pub(super) fn send_at(&self, at: HostTime) {
        let mut st = self.state.lock().unwrap();
        st.pending = Some(at.mono_ns);
        self.changed.notify_all();
        while st.released < at.mono_ns && !st.closed {
            st = self.changed.wait_timeout(st, Duration::from_millis(50)).unwrap().0;
        }
    }

    /// Emulator side: there is nothing more to send; waits until the host side is gone.
    pub(super) fn park(&self) {
        let mut st = self.state.lock().unwrap();
        while !st.closed {
            st = self.changed.wait_timeout(st, Duration::from_millis(50)).unwrap().0;
        }
    }

    /// Emulator side: `n` bytes written.
    pub(super) fn wrote(&self, n: usize) {
        self.state.lock().unwrap().written += n as u64;
    }

    /// Host side: `n` bytes read.
    pub(super) fn took(&self, n: usize) {
        self.state.lock().unwrap().read += n as u64;
    }

    /// Host side, before a read: returns once bytes are on their way or `timeout` has passed.
    /// While none are, the host has taken everything sent, so the next packet may go.
    fn before_read(&self, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        let mut st = self.state.lock().unwrap();
        loop {
            if st.written > st.read {
                return;
            }
            if let Some(at) = st.pending.take() {
                self.clock.sleep_until(at);
                st.released = st.released.max(at);
                self.changed.notify_all();
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return;
            }
            // The emulator wakes this when it asks to send again (its previous packet is then
            // written); bytes it sends without asking (replies while configuring) are seen on
            // the next look.
            st = self.changed.wait_timeout(st, left.min(Duration::from_millis(2))).unwrap().0;
        }
    }

    pub(super) fn close(&self) {
        self.state.lock().unwrap().closed = true;
        self.changed.notify_all();
    }
}

/// The host side of an emulator's pty behind a [`PaceGate`].
pub struct GatedHost {
    inner: TTYPort,
    gate: Arc<PaceGate>,
}

impl GatedHost {
    pub fn new(inner: TTYPort, gate: Arc<PaceGate>) -> Self {
        GatedHost { inner, gate }
    }
}

impl Drop for GatedHost {
    fn drop(&mut self) {
        self.gate.close();
    }
}

pub(super) fn counted(gate: &PaceGate, r: io::Result<usize>, count: fn(&PaceGate, usize)) -> io::Result<usize> {
    if let Ok(n) = r {
        count(gate, n);
    }
    r
}

impl sensorbox_xsens::driver::BytePort for GatedHost {
    fn read_timeout(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        self.gate.before_read(timeout);
        counted(&self.gate, sensorbox_xsens::driver::BytePort::read_timeout(&mut self.inner, buf, timeout), PaceGate::took)
    }
    fn write_timeout(&mut self, bytes: &[u8], timeout: Duration) -> io::Result<usize> {
        sensorbox_xsens::driver::BytePort::write_timeout(&mut self.inner, bytes, timeout)
    }
    fn set_baud_rate(&mut self, bps: u32) -> io::Result<()> {
        sensorbox_xsens::driver::BytePort::set_baud_rate(&mut self.inner, bps)
    }
}

impl Read for GatedHost {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        use serialport::SerialPort;
        self.gate.before_read(self.inner.timeout());
        counted(&self.gate, self.inner.read(buf), PaceGate::took)
    }
}

impl Write for GatedHost {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.inner.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.inner.flush()
    }
}

/// The emulator's side of the pty behind a [`PaceGate`]: counts what it writes.
pub(super) struct CountedMaster {
    pub(super) inner: TTYPort,
    pub(super) gate: Arc<PaceGate>,
}

impl sensorbox_xsens::driver::BytePort for CountedMaster {
    fn read_timeout(&mut self, buf: &mut [u8], timeout: Duration) -> io::Result<usize> {
        sensorbox_xsens::driver::BytePort::read_timeout(&mut self.inner, buf, timeout)
    }
    fn write_timeout(&mut self, bytes: &[u8], timeout: Duration) -> io::Result<usize> {
        counted(&self.gate, sensorbox_xsens::driver::BytePort::write_timeout(&mut self.inner, bytes, timeout), PaceGate::wrote)
    }
    fn set_baud_rate(&mut self, bps: u32) -> io::Result<()> {
        sensorbox_xsens::driver::BytePort::set_baud_rate(&mut self.inner, bps)
    }
}

impl sensorbox_xsens::emulator::HostBaud for CountedMaster {
    fn host_baud(&self) -> Option<u32> {
        self.inner.host_baud()
    }
}

/// An emulator thread of our own (the paced MTi-300's): stopped and joined when dropped.
pub(super) struct EmulatorThread {
    pub(super) stop: Arc<AtomicBool>,
    pub(super) thread: Option<std::thread::JoinHandle<()>>,
}

impl Drop for EmulatorThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Delegates to the pty; only reads go through the gate.
impl serialport::SerialPort for GatedHost {
    fn name(&self) -> Option<String> { self.inner.name() }
    fn baud_rate(&self) -> serialport::Result<u32> { self.inner.baud_rate() }
    fn data_bits(&self) -> serialport::Result<serialport::DataBits> { self.inner.data_bits() }
    fn flow_control(&self) -> serialport::Result<serialport::FlowControl> { self.inner.flow_control() }
    fn parity(&self) -> serialport::Result<serialport::Parity> { self.inner.parity() }
    fn stop_bits(&self) -> serialport::Result<serialport::StopBits> { self.inner.stop_bits() }
    fn timeout(&self) -> Duration { self.inner.timeout() }
    fn set_baud_rate(&mut self, baud_rate: u32) -> serialport::Result<()> { self.inner.set_baud_rate(baud_rate) }
    fn set_data_bits(&mut self, data_bits: serialport::DataBits) -> serialport::Result<()> { self.inner.set_data_bits(data_bits) }
    fn set_flow_control(&mut self, flow_control: serialport::FlowControl) -> serialport::Result<()> { self.inner.set_flow_control(flow_control) }
    fn set_parity(&mut self, parity: serialport::Parity) -> serialport::Result<()> { self.inner.set_parity(parity) }
    fn set_stop_bits(&mut self, stop_bits: serialport::StopBits) -> serialport::Result<()> { self.inner.set_stop_bits(stop_bits) }
    fn set_timeout(&mut self, timeout: Duration) -> serialport::Result<()> { self.inner.set_timeout(timeout) }
    fn write_request_to_send(&mut self, level: bool) -> serialport::Result<()> { self.inner.write_request_to_send(level) }
    fn write_data_terminal_ready(&mut self, level: bool) -> serialport::Result<()> { self.inner.write_data_terminal_ready(level) }
    fn read_clear_to_send(&mut self) -> serialport::Result<bool> { self.inner.read_clear_to_send() }
    fn read_data_set_ready(&mut self) -> serialport::Result<bool> { self.inner.read_data_set_ready() }
    fn read_ring_indicator(&mut self) -> serialport::Result<bool> { self.inner.read_ring_indicator() }
    fn read_carrier_detect(&mut self) -> serialport::Result<bool> { self.inner.read_carrier_detect() }
    fn bytes_to_read(&self) -> serialport::Result<u32> { self.inner.bytes_to_read() }
    fn bytes_to_write(&self) -> serialport::Result<u32> { self.inner.bytes_to_write() }
    fn clear(&self, buffer_to_clear: serialport::ClearBuffer) -> serialport::Result<()> { self.inner.clear(buffer_to_clear) }
    fn try_clone(&self) -> serialport::Result<Box<dyn serialport::SerialPort>> { self.inner.try_clone() }
    fn set_break(&self) -> serialport::Result<()> { self.inner.set_break() }
    fn clear_break(&self) -> serialport::Result<()> { self.inner.clear_break() }
}

/// `sensorbox sim`'s serial device: the real producer over its paced emulator. It ends after
/// the model's last measurement has arrived.
pub struct Paced<P: Producer> {
    dev: P,
    clock: Arc<VirtualClock>,
    /// Arrival instant of the model's last measurement (monotonic ns).
    last_mono_ns: u64,
    done: bool,
}

impl<P: Producer> Paced<P> {
    /// `dev` read on `clock` until the arrival instant `last_mono_ns` of its last measurement.
    pub fn new(dev: P, clock: Arc<VirtualClock>, last_mono_ns: u64) -> Self {
        Paced { dev, clock, last_mono_ns, done: false }
    }
}

impl<P: Producer> Producer for Paced<P> {
    fn describe(&self) -> DeviceDescription {
        self.dev.describe()
    }

    fn next(&mut self) -> Result<Vec<Sample>, DeviceError> {
        if self.done {
            return Err(DeviceError::Ended { device: self.dev.describe().name });
        }
        let began = Instant::now();
        let out = loop {
            match self.dev.next() {
                Ok(s) => break s,
                // The emulator sends without pause; silence is only a slow machine.
                Err(DeviceError::Silent { .. }) if began.elapsed() < OFFLINE_PATIENCE => continue,
                Err(e) => return Err(e),
            }
        };
        if self.clock.now().mono_ns >= self.last_mono_ns {
            self.done = true;
        }
        Ok(out)
    }
}

pub(super) fn last_arrival(world: &SimWorld, ms: &[SimMeasurement]) -> u64 {
    ms.last().map(|m| world.host(m.true_t + m.latency_s).mono_ns).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::devices::Clock;

    #[test]
    fn the_gate_lets_each_packet_go_at_its_instant_once_the_host_has_read_the_last() {
        use serialport::SerialPort;
        let start = HostTime { mono_ns: 1_000_000_000, real_ns: 1_700_000_000_000_000_000 };
        let clock = Arc::new(VirtualClock::new(start));
        let gate = PaceGate::new(clock.clone());
        let (mut master, mut slave) = TTYPort::pair().unwrap();
        slave.set_timeout(Duration::from_millis(500)).unwrap();
        // Arrival instants 7 ms apart; each packet is 3 bytes written at once.
        let at = move |k: u64| HostTime { mono_ns: start.mono_ns + 5_000_000 + k * 7_000_000, real_ns: start.real_ns + 5_000_000 + k * 7_000_000 };
        let g = gate.clone();
        let emulator = std::thread::spawn(move || {
            for k in 0..20u64 {
                g.send_at(at(k));
                master.write_all(&[k as u8; 3]).unwrap();
                g.wrote(3);
            }
            g.park();
        });
        let mut host = GatedHost { inner: slave, gate };
        for k in 0..20u64 {
            let mut got = Vec::new();
            while got.len() < 3 {
                let mut b = [0u8; 16];
                let n = Read::read(&mut host, &mut b).unwrap();
                got.extend_from_slice(&b[..n]);
            }
            // One packet per read, and the clock at its instant when it is read.
            assert_eq!(got, vec![k as u8; 3]);
            assert_eq!(clock.now(), at(k), "packet {k}");
        }
        drop(host);
        emulator.join().unwrap();
    }
}
