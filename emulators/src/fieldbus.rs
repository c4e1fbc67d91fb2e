//! Device emulators that speak the real wire protocols, as library components a plant
//! model can drive (the simulator and the process tests serve them on a pty or TCP
//! socket with [`Served`]):
//!
//! - [`VfdSlave`]: one RS-485 bus of Modbus RTU VFD slaves (any [`DriveMap`]) plus
//!   optional WT901C485 attitude sensors. Each drive ramps its output frequency
//!   linearly (acceleration/deceleration time from 0 to `max_hz`), stops itself on
//!   communication loss (latching its map's comm-loss fault), clears that fault on a
//!   fault-reset command as the drive does, and takes fault injection (fault code,
//!   exception replies, no reply, CRC corruption).
//! - [`SteerNode`]: an slcan adapter with four CiA 402-style wheel nodes behind it:
//!   rate-limited steering (default 90 deg in 2.35 s), first-order wheel-speed lag,
//!   TPDO feedback at a fixed period.
//!
//! Time is monotonic microseconds passed in; output bytes are appended to a `Vec`.

use fieldctl_codecs::canopen::{self, FrameMap, NodeCommand, WHEELS};
use fieldctl_codecs::drives::DriveMap;
use fieldctl_codecs::modbus::{
    self, ExceptionCode, RegisterBank, RtuTiming, SlaveCodec, SlaveRequest,
};
use fieldctl_codecs::slcan::{self, Command, Event};
use fieldctl_codecs::wt901;

/// Fault code an emulated SKI600 / INVT drive latches on communication loss (the
/// vendor's "CE", 485 communication fault). Each drive latches its map's
/// [`DriveMap::comm_loss_fault`]; this is the SKI600 map's.
pub const COMM_LOSS_FAULT: u16 = 0x0012;

/// Faults to inject into one emulated drive.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FaultInjection {
    /// Latch this drive fault code (0 = none): the drive coasts to 0 Hz and reports it.
    /// Its cause persists while injected, so a fault reset does not clear it.
    pub fault_code: u16,
    /// Answer every request with this Modbus exception.
    pub exception: Option<ExceptionCode>,
    /// Do not answer at all (device gone).
    pub no_reply: bool,
    /// Flip a bit of the CRC of every reply.
    pub corrupt_crc: bool,
}

/// Parameters of one emulated drive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VfdParams {
    pub slave: u8,
    pub map: DriveMap,
    /// Seconds to ramp from 0 to `map.max_hz`.
    pub accel_s: f32,
    /// Seconds to ramp from `map.max_hz` to 0.
    pub decel_s: f32,
    /// Seconds from `map.max_hz` to 0 on the map's quick-stop command
    /// (`cmd_quick_stop`); None: the quick stop ramps down at `decel_s`, as a drive
    /// whose quick-stop deceleration is left at the normal one.
    pub quick_s: Option<f32>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Run {
    Stopped,
    /// Stopped by the quick-stop command: ramps down at the quick-stop rate.
    QuickStopped,
    Forward,
    Reverse,
}

/// One emulated VFD.
#[derive(Debug, Clone)]
pub struct VfdDrive {
    pub params: VfdParams,
    run: Run,
    control_word: u16,
    setpoint_raw: u16,
    /// Signed output frequency, Hz (negative = reverse).
    output_hz: f32,
    fault_code: u16,
    comm_timeout_raw: u16,
    last_request_us: Option<u64>,
    last_step_us: Option<u64>,
    pub inject: FaultInjection,
    /// Writes accepted (control and setpoint), for tests.
    pub writes: u64,
    /// Fault-reset commands acted on (rising edges of the reset command), for tests.
    pub resets: u64,
}

impl VfdDrive {
    pub fn new(params: VfdParams) -> Self {
        Self {
            params,
            run: Run::Stopped,
            control_word: params.map.cmd_stop,
            setpoint_raw: 0,
            output_hz: 0.0,
            fault_code: 0,
            comm_timeout_raw: 0,
            last_request_us: None,
            last_step_us: None,
            inject: FaultInjection::default(),
            writes: 0,
            resets: 0,
        }
    }

    /// Signed output frequency, Hz (negative = reverse).
    pub fn output_hz(&self) -> f32 {
        self.output_hz
    }

    pub fn setpoint_hz(&self) -> f32 {
        self.params.map.decode_setpoint(self.setpoint_raw)
    }

    pub fn is_running(&self) -> bool {
        !self.stopped()
    }

    fn stopped(&self) -> bool {
        matches!(self.run, Run::Stopped | Run::QuickStopped)
    }

    pub fn fault_code(&self) -> u16 {
        if self.inject.fault_code != 0 {
            self.inject.fault_code
        } else {
            self.fault_code
        }
    }

    pub fn control_word(&self) -> u16 {
        self.control_word
    }

    /// Comm-loss timeout the master configured, seconds (0 = disabled).
    pub fn comm_timeout_s(&self) -> f32 {
        f32::from(self.comm_timeout_raw) * self.params.map.comm_timeout_lsb_s
    }

    fn status_word(&self) -> u16 {
        let m = &self.params.map;
        if self.fault_code() != 0
            && let Some(f) = m.status_fault
        {
            return f;
        }
        match self.run {
            Run::Forward => m.status_forward,
            Run::Reverse => m.status_reverse,
            // A drive ramping down after a stop still runs until 0 Hz.
            Run::Stopped | Run::QuickStopped if self.output_hz > 0.0 => m.status_forward,
            Run::Stopped | Run::QuickStopped if self.output_hz < 0.0 => m.status_reverse,
            Run::Stopped | Run::QuickStopped => m.status_stopped,
        }
    }

    /// Advance the ramp and the comm-loss watchdog to `now_us`.
    pub fn step(&mut self, now_us: u64) {
        let dt = self
            .last_step_us
            .map_or(0.0, |t| now_us.saturating_sub(t) as f32 * 1e-6);
        self.last_step_us = Some(now_us);
        let timeout_us = (self.comm_timeout_s() * 1e6) as u64;
        if timeout_us > 0
            && !self.stopped()
            && let Some(last) = self.last_request_us
            && now_us.saturating_sub(last) > timeout_us
        {
            self.fault_code = self.params.map.comm_loss_fault;
        }
        if self.fault_code() != 0 {
            self.run = Run::Stopped;
        }
        let target = match self.run {
            Run::Stopped | Run::QuickStopped => 0.0,
            Run::Forward => self.setpoint_hz(),
            Run::Reverse => -self.setpoint_hz(),
        };
        let max = self.params.map.max_hz;
        let up = max / self.params.accel_s.max(1e-3);
        let down = match (self.run, self.params.quick_s) {
            (Run::QuickStopped, Some(q)) => max / q.max(1e-3),
            _ => max / self.params.decel_s.max(1e-3),
        };
        let out = self.output_hz;
        // Moving away from zero accelerates; towards (or through) zero decelerates.
        let next = if self.fault_code() != 0 {
            // Coast: the emulator models it as the deceleration ramp.
            approach(out, 0.0, down * dt)
        } else if out == 0.0 || (target * out > 0.0 && target.abs() > out.abs()) {
            approach(out, target, up * dt)
        } else if target * out >= 0.0 {
            approach(out, target, down * dt)
        } else {
            // Reversal: decelerate to 0 first.
            approach(out, 0.0, down * dt)
        };
        self.output_hz = next;
    }

    /// The fault-reset command, as the drive acts on it (on the change of the control
    /// word to the reset value, a rising edge): a latched fault whose cause is gone
    /// clears. The latched comm-loss fault's cause is gone, since this request came
    /// over the bus; an injected fault stands for a cause that persists (a motor fault,
    /// an overcurrent) and stays. A drive without a fault ignores the reset.
    fn fault_reset(&mut self) {
        self.resets += 1;
        if self.fault_code == self.params.map.comm_loss_fault {
            self.fault_code = 0;
        }
    }

    fn read_reg(&self, addr: u16) -> Result<u16, ExceptionCode> {
        let m = &self.params.map;
        if addr == m.status_reg {
            Ok(self.status_word())
        } else if addr == m.output_freq_reg {
            Ok(m.encode_output_hz(self.output_hz))
        } else if addr == m.fault_reg {
            Ok(self.fault_code())
        } else if addr == m.setpoint_reg {
            Ok(self.setpoint_raw)
        } else if addr == m.control_reg {
            Ok(self.control_word)
        } else if Some(addr) == m.comm_timeout_reg {
            Ok(self.comm_timeout_raw)
        } else {
            Err(ExceptionCode::ILLEGAL_DATA_ADDRESS)
        }
    }

    fn write_reg(&mut self, addr: u16, value: u16) -> Result<(), ExceptionCode> {
        let m = self.params.map;
        if addr == m.control_reg {
            let run = if value == m.cmd_run_forward {
                Some(Run::Forward)
            } else if value == m.cmd_run_reverse {
                Some(Run::Reverse)
            } else if Some(value) == m.cmd_quick_stop {
                Some(Run::QuickStopped)
            } else if value == m.cmd_stop || value == 5 || value == 6 {
                Some(Run::Stopped)
            } else if value == m.cmd_fault_reset {
                if self.control_word != value {
                    self.fault_reset();
                }
                None
            } else {
                return Err(ExceptionCode::ILLEGAL_DATA_VALUE);
            };
            if let Some(r) = run {
                if self.fault_code() != 0 && !matches!(r, Run::Stopped | Run::QuickStopped) {
                    // A faulted drive refuses to run until reset.
                    return Err(ExceptionCode::SERVER_DEVICE_FAILURE);
                }
                self.run = r;
            }
            self.control_word = value;
            self.writes += 1;
            Ok(())
        } else if addr == m.setpoint_reg {
            let hz = m.decode_setpoint(value);
            if hz > m.max_hz + 1e-3 {
                return Err(ExceptionCode::ILLEGAL_DATA_VALUE);
            }
            self.setpoint_raw = value;
            self.writes += 1;
            Ok(())
        } else if Some(addr) == m.comm_timeout_reg {
            if value > 600 {
                return Err(ExceptionCode::ILLEGAL_DATA_VALUE);
            }
            self.comm_timeout_raw = value;
            Ok(())
        } else {
            Err(ExceptionCode::ILLEGAL_DATA_ADDRESS)
        }
    }
}

fn approach(x: f32, target: f32, step: f32) -> f32 {
    if (target - x).abs() <= step {
        target
    } else {
        x + step * (target - x).signum()
    }
}

struct DriveBank<'a>(&'a mut VfdDrive);

impl RegisterBank for DriveBank<'_> {
    fn read(&mut self, addr: u16) -> Result<u16, ExceptionCode> {
        self.0.read_reg(addr)
    }
    fn write(&mut self, addr: u16, value: u16) -> Result<(), ExceptionCode> {
        self.0.write_reg(addr, value)
    }
}

/// An emulated WT901C485 attitude sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wt901Device {
    pub slave: u8,
    pub roll_deg: f64,
    pub pitch_deg: f64,
    pub yaw_deg: f64,
    pub rate_dps: [f64; 3],
    pub inject: FaultInjection,
}

impl Wt901Device {
    pub fn new(slave: u8) -> Self {
        Self {
            slave,
            roll_deg: 0.0,
            pitch_deg: 0.0,
            yaw_deg: 0.0,
            rate_dps: [0.0; 3],
            inject: FaultInjection::default(),
        }
    }
}

impl RegisterBank for Wt901Device {
    fn read(&mut self, addr: u16) -> Result<u16, ExceptionCode> {
        let rate = |v: f64| ((v / 2000.0 * 32768.0).round() as i32).clamp(-32768, 32767) as i16;
        match addr {
            // 1 g on z at rest.
            0x36 => Ok(2048),
            0x34 | 0x35 | 0x3A..=0x3C => Ok(0),
            0x37..=0x39 => Ok(rate(self.rate_dps[usize::from(addr - 0x37)]) as u16),
            0x3D => Ok(wt901::encode_angle(self.roll_deg)),
            0x3E => Ok(wt901::encode_angle(self.pitch_deg)),
            0x3F => Ok(wt901::encode_angle(self.yaw_deg)),
            _ => Err(ExceptionCode::ILLEGAL_DATA_ADDRESS),
        }
    }
    fn write(&mut self, _addr: u16, _value: u16) -> Result<(), ExceptionCode> {
        Err(ExceptionCode::ILLEGAL_DATA_ADDRESS)
    }
}

/// Counters of the bus emulator.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusStats {
    pub requests: u64,
    pub replies: u64,
    pub suppressed: u64,
}

/// One RS-485 bus of emulated slaves.
pub struct VfdSlave {
    codec: SlaveCodec,
    drives: Vec<VfdDrive>,
    imus: Vec<Wt901Device>,
    pub stats: BusStats,
}

impl VfdSlave {
    /// `timing`: Some for a serial line (silence resets framing), None for a stream.
    pub fn new(drives: Vec<VfdParams>, timing: Option<RtuTiming>) -> Self {
        Self {
            codec: SlaveCodec::new(timing),
            drives: drives.into_iter().map(VfdDrive::new).collect(),
            imus: Vec::new(),
            stats: BusStats::default(),
        }
    }

    pub fn add_imu(&mut self, dev: Wt901Device) {
        self.imus.push(dev);
    }

    pub fn imu_mut(&mut self, slave: u8) -> Option<&mut Wt901Device> {
        self.imus.iter_mut().find(|d| d.slave == slave)
    }

    pub fn drive(&self, slave: u8) -> Option<&VfdDrive> {
        self.drives.iter().find(|d| d.params.slave == slave)
    }

    pub fn drive_mut(&mut self, slave: u8) -> Option<&mut VfdDrive> {
        self.drives.iter_mut().find(|d| d.params.slave == slave)
    }

    pub fn drives(&self) -> &[VfdDrive] {
        &self.drives
    }

    /// Signed output frequency of the drive at `slave`, Hz (what the plant reads).
    pub fn output_hz(&self, slave: u8) -> Option<f32> {
        self.drive(slave).map(VfdDrive::output_hz)
    }

    pub fn inject(&mut self, slave: u8, f: FaultInjection) -> bool {
        if let Some(d) = self.drive_mut(slave) {
            d.inject = f;
            return true;
        }
        if let Some(d) = self.imu_mut(slave) {
            d.inject = f;
            return true;
        }
        false
    }

    /// Slave-codec counters (CRC errors and noise seen on the wire).
    pub fn codec_stats(&self) -> modbus::SlaveStats {
        self.codec.stats
    }

    pub fn step(&mut self, now_us: u64) {
        for d in &mut self.drives {
            d.step(now_us);
        }
    }

    /// Feed received bytes; replies are appended to `out`.
    pub fn on_bytes(&mut self, bytes: &[u8], now_us: u64, out: &mut Vec<u8>) {
        for &b in bytes {
            if let Some(req) = self.codec.push(b, now_us) {
                self.handle(&req, now_us, out);
            }
        }
    }

    fn handle(&mut self, req: &SlaveRequest, now_us: u64, out: &mut Vec<u8>) {
        self.stats.requests += 1;
        let slave = req.slave();
        let mut buf = [0u8; modbus::MAX_FRAME];
        if slave == 0 {
            // Broadcast write: every drive executes, nobody answers.
            for d in &mut self.drives {
                d.step(now_us);
                modbus::serve(req, &mut DriveBank(d), &mut buf);
            }
            return;
        }
        let (n, inject) = if let Some(d) = self.drives.iter_mut().find(|d| d.params.slave == slave)
        {
            d.step(now_us);
            let inject = d.inject;
            if inject.no_reply {
                (0, inject)
            } else {
                d.last_request_us = Some(now_us);
                let n = match inject.exception {
                    Some(code) => modbus::encode_exception(slave, req.function(), code, &mut buf),
                    None => modbus::serve(req, &mut DriveBank(d), &mut buf),
                };
                (n, inject)
            }
        } else if let Some(d) = self.imus.iter_mut().find(|d| d.slave == slave) {
            let inject = d.inject;
            let n = if inject.no_reply {
                0
            } else if let Some(code) = inject.exception {
                modbus::encode_exception(slave, req.function(), code, &mut buf)
            } else {
                modbus::serve(req, d, &mut buf)
            };
            (n, inject)
        } else {
            // Nobody at this address: silence, as on a real bus.
            return;
        };
        if n == 0 {
            self.stats.suppressed += 1;
            return;
        }
        if inject.corrupt_crc {
            buf[n - 1] ^= 0x01;
        }
        self.stats.replies += 1;
        out.extend_from_slice(&buf[..n]);
    }
}

/// Parameters of the steering node emulator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SteerParams {
    pub map: FrameMap,
    /// Steering rate limit, rad/s (default 90 deg in 2.35 s).
    pub max_rate_rad_s: f32,
    /// Wheel speed first-order lag time constant, s.
    pub speed_tau_s: f32,
    /// Steering angle limit, rad.
    pub max_angle_rad: f32,
    /// TPDO period, us.
    pub tpdo_period_us: u64,
    /// Heartbeat period, us.
    pub heartbeat_period_us: u64,
    /// Halt the wheels if no RPDO arrives within this time, us (0 = never).
    pub comm_timeout_us: u64,
}

impl Default for SteerParams {
    fn default() -> Self {
        Self {
            map: FrameMap::default(),
            max_rate_rad_s: 90f32.to_radians() / 2.35,
            speed_tau_s: 0.3,
            max_angle_rad: 100f32.to_radians(),
            tpdo_period_us: 20_000,
            heartbeat_period_us: 200_000,
            comm_timeout_us: 500_000,
        }
    }
}

/// State of one emulated wheel node.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct WheelState {
    pub target_angle_rad: f32,
    pub angle_rad: f32,
    pub target_speed_mps: f32,
    pub speed_mps: f32,
    pub controlword: u16,
    pub operational: bool,
    pub fault_code: u16,
    /// Frames addressed to this node that the node acted on.
    pub commands: u64,
}

impl WheelState {
    /// Whether the drive executes motion (enabled, not halted, not faulted).
    pub fn enabled(&self) -> bool {
        self.operational
            && self.fault_code == 0
            && self.controlword & canopen::CW_ENABLE_OPERATION == canopen::CW_ENABLE_OPERATION
            && self.controlword & canopen::CW_HALT == 0
    }
}

/// An slcan adapter with four emulated CiA 402-style wheel nodes.
pub struct SteerNode {
    pub params: SteerParams,
    decoder: slcan::Decoder,
    open: bool,
    pub bitrate: Option<u8>,
    wheels: [WheelState; WHEELS],
    last_step_us: Option<u64>,
    last_rpdo_us: Option<u64>,
    next_tpdo_us: u64,
    next_hb_us: u64,
    /// Lines the decoder rejected (noise on the wire).
    pub bad_lines: u64,
    /// Set to stop answering (adapter unplugged).
    pub silent: bool,
}

impl SteerNode {
    pub fn new(params: SteerParams) -> Self {
        Self {
            params,
            decoder: slcan::Decoder::new(),
            open: false,
            bitrate: None,
            wheels: [WheelState::default(); WHEELS],
            last_step_us: None,
            last_rpdo_us: None,
            next_tpdo_us: 0,
            next_hb_us: 0,
            bad_lines: 0,
            silent: false,
        }
    }

    pub fn is_open(&self) -> bool {
        self.open
    }

    pub fn wheel(&self, i: usize) -> WheelState {
        self.wheels[i % WHEELS]
    }

    /// The plant sets the measured angle and speed (it owns the physics).
    pub fn set_actual(&mut self, wheel: usize, angle_rad: f32, speed_mps: f32) {
        let w = &mut self.wheels[wheel % WHEELS];
        if angle_rad.is_finite() && speed_mps.is_finite() {
            w.angle_rad = angle_rad;
            w.speed_mps = speed_mps;
        }
    }

    pub fn inject_fault(&mut self, wheel: usize, code: u16) {
        self.wheels[wheel % WHEELS].fault_code = code;
    }

    fn reply(&self, out: &mut Vec<u8>, ok: bool) {
        if !self.silent {
            out.push(if ok { b'\r' } else { 0x07 });
        }
    }

    pub fn on_bytes(&mut self, bytes: &[u8], now_us: u64, out: &mut Vec<u8>) {
        for &b in bytes {
            let Some(ev) = self.decoder.push(b) else {
                continue;
            };
            match ev {
                Ok(Event::Command(Command::Open)) | Ok(Event::Command(Command::ListenOnly)) => {
                    let ok = !self.open && self.bitrate.is_some();
                    self.open |= ok;
                    self.reply(out, ok);
                }
                Ok(Event::Command(Command::Close)) => {
                    let ok = self.open;
                    self.open = false;
                    self.reply(out, ok);
                }
                Ok(Event::Command(Command::Bitrate(n))) => {
                    // Lawicel: the bit rate can only be set while the channel is closed.
                    let ok = !self.open;
                    if ok {
                        self.bitrate = Some(n);
                    }
                    self.reply(out, ok);
                }
                Ok(Event::Frame(f)) => {
                    if !self.open {
                        self.reply(out, false);
                        continue;
                    }
                    if !self.silent {
                        out.extend_from_slice(
                            if matches!(f.id(), fieldctl_codecs::can::CanId::Standard(_)) {
                                b"z\r"
                            } else {
                                b"Z\r"
                            },
                        );
                    }
                    self.on_frame(&f, now_us);
                }
                Ok(_) => {}
                Err(_) => {
                    self.bad_lines += 1;
                    self.reply(out, false);
                }
            }
        }
    }

    fn on_frame(&mut self, f: &fieldctl_codecs::can::CanFrame, now_us: u64) {
        let map = self.params.map;
        match map.decode_command(f) {
            Some(NodeCommand::Nmt { command, node }) => {
                for (i, w) in self.wheels.iter_mut().enumerate() {
                    if node == 0 || node == map.nodes[i] {
                        match command {
                            canopen::NMT_START => w.operational = true,
                            _ => w.operational = false,
                        }
                    }
                }
            }
            Some(NodeCommand::Position {
                wheel,
                controlword,
                angle_rad,
            }) => {
                let w = &mut self.wheels[wheel];
                w.controlword = controlword;
                if controlword & canopen::CW_FAULT_RESET != 0 {
                    w.fault_code = 0;
                }
                if angle_rad.is_finite() {
                    let lim = self.params.max_angle_rad;
                    w.target_angle_rad = angle_rad.clamp(-lim, lim);
                }
                w.commands += 1;
                self.last_rpdo_us = Some(now_us);
            }
            Some(NodeCommand::Velocity {
                wheel,
                controlword,
                speed_mps,
            }) => {
                let w = &mut self.wheels[wheel];
                w.controlword = controlword;
                w.target_speed_mps = speed_mps;
                w.commands += 1;
                self.last_rpdo_us = Some(now_us);
            }
            None => {}
        }
    }

    /// Advance the wheels to `now_us` and emit due TPDO/heartbeat frames into `out`.
    pub fn step(&mut self, now_us: u64, out: &mut Vec<u8>) {
        let dt = self
            .last_step_us
            .map_or(0.0, |t| now_us.saturating_sub(t) as f32 * 1e-6);
        self.last_step_us = Some(now_us);
        let comm_lost = self.params.comm_timeout_us > 0
            && self
                .last_rpdo_us
                .is_some_and(|t| now_us.saturating_sub(t) > self.params.comm_timeout_us);
        let rate = self.params.max_rate_rad_s * dt;
        let alpha = if self.params.speed_tau_s > 0.0 {
            1.0 - (-dt / self.params.speed_tau_s).exp()
        } else {
            1.0
        };
        for w in &mut self.wheels {
            let enabled = w.enabled() && !comm_lost;
            if enabled {
                w.angle_rad = approach(w.angle_rad, w.target_angle_rad, rate);
                w.speed_mps += alpha * (w.target_speed_mps - w.speed_mps);
            } else {
                // Halted or disabled: angle holds, the wheel brakes along the same lag.
                w.speed_mps += alpha * (0.0 - w.speed_mps);
            }
        }
        if !self.open || self.silent {
            return;
        }
        let map = self.params.map;
        let mut line = [0u8; slcan::MAX_LINE];
        if now_us >= self.next_tpdo_us {
            self.next_tpdo_us = now_us + self.params.tpdo_period_us;
            for (i, w) in self.wheels.iter().enumerate() {
                if !w.operational {
                    continue;
                }
                let mut sw = if w.enabled() {
                    canopen::SW_OPERATION_ENABLED
                } else {
                    0x0023
                };
                if w.fault_code != 0 {
                    sw |= canopen::SW_FAULT;
                }
                if let Ok(f) = map.position_feedback(i, sw, w.angle_rad) {
                    let n = slcan::encode_frame(&f, &mut line);
                    out.extend_from_slice(&line[..n]);
                }
                if let Ok(f) = map.velocity_feedback(i, w.fault_code, w.speed_mps) {
                    let n = slcan::encode_frame(&f, &mut line);
                    out.extend_from_slice(&line[..n]);
                }
            }
        }
        if now_us >= self.next_hb_us {
            self.next_hb_us = now_us + self.params.heartbeat_period_us;
            for (i, w) in self.wheels.iter().enumerate() {
                let state = if w.operational {
                    canopen::HB_OPERATIONAL
                } else {
                    canopen::HB_PRE_OPERATIONAL
                };
                let n = slcan::encode_frame(&map.heartbeat(i, state), &mut line);
                out.extend_from_slice(&line[..n]);
            }
        }
    }
}

/// An emulated device that speaks bytes: [`VfdSlave`] (Modbus RTU), [`SteerNode`]
/// (slcan).
pub trait WireDevice {
    /// Bytes received from the bridge at `now_us`; replies are appended to `out`.
    fn on_bytes(&mut self, bytes: &[u8], now_us: u64, out: &mut Vec<u8>);
    /// Advance the device to `now_us`; spontaneous output (CAN TPDOs) goes to `out`.
    fn step(&mut self, now_us: u64, out: &mut Vec<u8>);
}

impl WireDevice for VfdSlave {
    fn on_bytes(&mut self, bytes: &[u8], now_us: u64, out: &mut Vec<u8>) {
        VfdSlave::on_bytes(self, bytes, now_us, out);
    }
    fn step(&mut self, now_us: u64, _out: &mut Vec<u8>) {
        VfdSlave::step(self, now_us);
    }
}

impl WireDevice for SteerNode {
    fn on_bytes(&mut self, bytes: &[u8], now_us: u64, out: &mut Vec<u8>) {
        SteerNode::on_bytes(self, bytes, now_us, out);
    }
    fn step(&mut self, now_us: u64, out: &mut Vec<u8>) {
        SteerNode::step(self, now_us, out);
    }
}

/// An emulator served on a link (a pty master, a TCP stream): the plain API a plant
/// loop calls once per step.
///
/// ```text
/// let mut bank = Served::new(VfdSlave::new(..), Box::new(pty.into_master_link()));
/// loop { bank.poll_io(sim_now_us, Duration::from_millis(2))?; plant(bank.device.output_hz(1)); }
/// ```
pub struct Served<D> {
    pub device: D,
    link: Box<dyn io_bridge::transport::Link>,
    rx: [u8; 512],
    out: Vec<u8>,
}

impl<D: WireDevice> Served<D> {
    pub fn new(device: D, link: Box<dyn io_bridge::transport::Link>) -> Self {
        Self {
            device,
            link,
            rx: [0; 512],
            out: Vec::with_capacity(512),
        }
    }

    /// Wait at most `wait` for bytes, answer them, advance the device to `now_us`
    /// (device time: machine time in the simulator) and write its output. Returns
    /// the bytes received.
    pub fn poll_io(
        &mut self,
        now_us: u64,
        wait: std::time::Duration,
    ) -> Result<usize, io_bridge::transport::TransportError> {
        use io_bridge::transport::ReadOutcome;
        self.out.clear();
        let mut got = 0;
        let mut wait = wait;
        // Drain what is there; only the first read waits.
        for _ in 0..16 {
            match self.link.read_timeout(&mut self.rx, wait)? {
                ReadOutcome::Data(n) => {
                    got += n;
                    self.device.on_bytes(&self.rx[..n], now_us, &mut self.out);
                }
                ReadOutcome::Timeout | ReadOutcome::Closed => break,
            }
            wait = std::time::Duration::ZERO;
        }
        self.device.step(now_us, &mut self.out);
        if !self.out.is_empty() {
            self.link
                .write_all_timeout(&self.out, std::time::Duration::from_millis(200))?;
        }
        Ok(got)
    }

    pub fn into_parts(self) -> (D, Box<dyn io_bridge::transport::Link>) {
        (self.device, self.link)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fieldctl_codecs::drives::DriveModel;
    use fieldctl_codecs::modbus::{Link, Master, Request};

    fn bus() -> VfdSlave {
        let map = DriveMap::builtin(DriveModel::Ski600, 50.0);
        VfdSlave::new(
            vec![
                VfdParams {
                    slave: 1,
                    map,
                    accel_s: 5.0,
                    decel_s: 2.5,
                    quick_s: None,
                },
                VfdParams {
                    slave: 2,
                    map,
                    accel_s: 5.0,
                    decel_s: 2.5,
                    quick_s: None,
                },
            ],
            None,
        )
    }

    fn transact(
        bus: &mut VfdSlave,
        req: &Request,
        now: u64,
    ) -> Result<modbus::Response, modbus::ModbusError> {
        let mut m = Master::new(Link::Stream, 100_000);
        let mut tx = [0; modbus::MAX_FRAME];
        let n = m.start(req, now, &mut tx).unwrap();
        let mut out = Vec::new();
        bus.on_bytes(&tx[..n], now, &mut out);
        match m.feed(&out, now) {
            Some(r) => r,
            None => m.poll(now + 100_000).unwrap(),
        }
    }

    #[test]
    fn ramp_is_linear_in_time() {
        let mut b = bus();
        transact(
            &mut b,
            &Request::write_multiple(1, 0x2000, &[1, 4000]).unwrap(),
            0,
        )
        .unwrap();
        // 50 Hz in 5 s = 10 Hz/s: after 1 s, 10 Hz; at 4 s, 40 Hz (setpoint reached).
        for t in 1..=50 {
            b.step(t * 100_000);
            if t == 10 {
                assert!((b.output_hz(1).unwrap() - 10.0).abs() < 1e-3);
            }
        }
        assert!((b.output_hz(1).unwrap() - 40.0).abs() < 1e-3);
        assert_eq!(b.output_hz(2), Some(0.0));
        // Stop: decelerates at 20 Hz/s.
        transact(
            &mut b,
            &Request::WriteSingle {
                slave: 1,
                addr: 0x2000,
                value: 5,
            },
            5_000_000,
        )
        .unwrap();
        b.step(6_000_000);
        assert!((b.output_hz(1).unwrap() - 20.0).abs() < 1e-3);
        let r = transact(
            &mut b,
            &Request::ReadHolding {
                slave: 1,
                start: 0x3000,
                count: 1,
            },
            6_000_000,
        )
        .unwrap();
        assert_eq!(r.registers(), &[2000]);
    }

    #[test]
    fn quick_stop_decelerates_at_its_own_rate() {
        let mut b = bus();
        let map = DriveMap::builtin(DriveModel::Ski600, 50.0);
        let quick = map.cmd_quick_stop.unwrap();
        // slave 1: quick stop 0.5 s from 50 Hz (100 Hz/s); slave 2 has none configured
        // and stops at its normal 20 Hz/s
        b.drive_mut(1).unwrap().params.quick_s = Some(0.5);
        for slave in [1, 2] {
            transact(
                &mut b,
                &Request::write_multiple(slave, 0x2000, &[1, 4000]).unwrap(),
                0,
            )
            .unwrap();
        }
        for t in 1..=50 {
            b.step(t * 100_000);
        }
        for slave in [1, 2] {
            transact(
                &mut b,
                &Request::WriteSingle {
                    slave,
                    addr: 0x2000,
                    value: quick,
                },
                5_000_000,
            )
            .unwrap();
        }
        b.step(5_200_000);
        assert!(
            (b.output_hz(1).unwrap() - 20.0).abs() < 1e-3,
            "{:?}",
            b.output_hz(1)
        );
        assert!(
            (b.output_hz(2).unwrap() - 36.0).abs() < 1e-3,
            "{:?}",
            b.output_hz(2)
        );
        // still turning: the status says so until 0 Hz
        assert!(!b.drive(1).unwrap().is_running());
        b.step(5_400_000);
        assert_eq!(b.output_hz(1), Some(0.0));
        assert!(b.output_hz(2).unwrap() > 30.0);
    }

    #[test]
    fn injected_faults_show_on_the_wire() {
        let mut b = bus();
        b.inject(
            2,
            FaultInjection {
                exception: Some(ExceptionCode::SERVER_DEVICE_BUSY),
                ..Default::default()
            },
        );
        let r = transact(
            &mut b,
            &Request::ReadHolding {
                slave: 2,
                start: 0x2100,
                count: 1,
            },
            0,
        );
        assert_eq!(
            r,
            Err(modbus::ModbusError::Exception {
                slave: 2,
                function: 3,
                code: ExceptionCode(6)
            })
        );
        b.inject(
            2,
            FaultInjection {
                corrupt_crc: true,
                ..Default::default()
            },
        );
        let r = transact(
            &mut b,
            &Request::ReadHolding {
                slave: 2,
                start: 0x2100,
                count: 1,
            },
            0,
        );
        assert!(
            matches!(r, Err(modbus::ModbusError::BadCrc { .. })),
            "{r:?}"
        );
        b.inject(
            2,
            FaultInjection {
                no_reply: true,
                ..Default::default()
            },
        );
        let r = transact(
            &mut b,
            &Request::ReadHolding {
                slave: 2,
                start: 0x2100,
                count: 1,
            },
            0,
        );
        assert_eq!(r, Err(modbus::ModbusError::Timeout));
        b.inject(
            2,
            FaultInjection {
                fault_code: 7,
                ..Default::default()
            },
        );
        let r = transact(
            &mut b,
            &Request::ReadHolding {
                slave: 2,
                start: 0x2100,
                count: 1,
            },
            0,
        );
        assert_eq!(r.unwrap().registers(), &[4]);
        let r = transact(
            &mut b,
            &Request::ReadHolding {
                slave: 2,
                start: 0x2102,
                count: 1,
            },
            0,
        );
        assert_eq!(r.unwrap().registers(), &[7]);
        // Unmapped register: exception 02, as a real drive answers.
        let r = transact(
            &mut b,
            &Request::ReadHolding {
                slave: 1,
                start: 0x2100,
                count: 2,
            },
            0,
        );
        assert_eq!(
            r,
            Err(modbus::ModbusError::Exception {
                slave: 1,
                function: 3,
                code: ExceptionCode(2)
            })
        );
    }

    #[test]
    fn comm_loss_stops_the_drive() {
        let mut b = bus();
        transact(
            &mut b,
            &Request::WriteSingle {
                slave: 1,
                addr: 0x2001,
                value: 3000,
            },
            0,
        )
        .unwrap();
        transact(
            &mut b,
            &Request::WriteSingle {
                slave: 1,
                addr: 0x2000,
                value: 1,
            },
            0,
        )
        .unwrap();
        // SKI600 map has no built-in timeout register; use an INVT drive.
        let invt = DriveMap::builtin(DriveModel::InvtGd, 50.0);
        let mut b2 = VfdSlave::new(
            vec![VfdParams {
                slave: 1,
                map: invt,
                accel_s: 1.0,
                decel_s: 1.0,
                quick_s: None,
            }],
            None,
        );
        transact(
            &mut b2,
            &Request::WriteSingle {
                slave: 1,
                addr: 0x0E04,
                value: 5,
            },
            0,
        )
        .unwrap();
        transact(
            &mut b2,
            &Request::write_multiple(1, 0x2000, &[1, 3000]).unwrap(),
            0,
        )
        .unwrap();
        b2.step(400_000);
        assert!(b2.drive(1).unwrap().is_running());
        b2.step(600_000);
        assert!(!b2.drive(1).unwrap().is_running());
        assert_eq!(b2.drive(1).unwrap().fault_code(), COMM_LOSS_FAULT);
        // Without a timeout configured the other bus keeps running.
        b.step(10_000_000);
        assert!(b.drive(1).unwrap().is_running());
    }

    /// A comm-loss drive on the bytes of the wire: an INVT-map drive at slave 1 with
    /// a 0.5 s timeout, run and then left without requests.
    fn comm_lost_drive() -> VfdSlave {
        let invt = DriveMap::builtin(DriveModel::InvtGd, 50.0);
        let mut b = VfdSlave::new(
            vec![VfdParams {
                slave: 1,
                map: invt,
                accel_s: 1.0,
                decel_s: 1.0,
                quick_s: None,
            }],
            None,
        );
        let mut out = Vec::new();
        // FC06 0x0E04 = 5 (0.5 s), then FC16 [0x2000, 0x2001] = [1 run forward, 3000].
        let mut frame = vec![0x01, 0x06, 0x0E, 0x04, 0x00, 0x05];
        frame.extend_from_slice(&modbus::crc16(&frame).to_le_bytes());
        out.clear();
        b.on_bytes(&frame, 0, &mut out);
        assert_eq!(out, frame, "FC06 echo");
        let req = [
            0x01, 0x10, 0x20, 0x00, 0x00, 0x02, 0x04, 0x00, 0x01, 0x0B, 0xB8, 0x3C, 0xEC,
        ];
        out.clear();
        b.on_bytes(&req, 0, &mut out);
        assert_eq!(out, [0x01, 0x10, 0x20, 0x00, 0x00, 0x02, 0x4A, 0x08]);
        b.step(600_000);
        assert_eq!(b.drive(1).unwrap().fault_code(), 0x0012);
        b
    }

    const READ_FAULT: [u8; 8] = [0x01, 0x03, 0x21, 0x02, 0x00, 0x01, 0x2F, 0xF6];
    const RESET: [u8; 8] = [0x01, 0x06, 0x20, 0x00, 0x00, 0x07, 0xC3, 0xC8];
    const STOP: [u8; 8] = [0x01, 0x06, 0x20, 0x00, 0x00, 0x05, 0x42, 0x09];
    const RUN_3000: [u8; 13] = [
        0x01, 0x10, 0x20, 0x00, 0x00, 0x02, 0x04, 0x00, 0x01, 0x0B, 0xB8, 0x3C, 0xEC,
    ];

    #[test]
    fn fault_reset_clears_a_comm_loss_fault_on_the_wire() {
        let mut b = comm_lost_drive();
        let mut out = Vec::new();
        b.on_bytes(&READ_FAULT, 700_000, &mut out);
        assert_eq!(
            out,
            [0x01, 0x03, 0x02, 0x00, 0x12, 0x38, 0x49],
            "fault 0x0012"
        );
        // A faulted drive refuses to run: exception 04 (server device failure).
        out.clear();
        b.on_bytes(&RUN_3000, 700_000, &mut out);
        assert_eq!(out, [0x01, 0x90, 0x04, 0x4D, 0xC3]);
        // FC06 0x2000 = 7 (fault reset): echoed, and the fault is gone.
        out.clear();
        b.on_bytes(&RESET, 710_000, &mut out);
        assert_eq!(out, RESET);
        assert_eq!(b.drive(1).unwrap().resets, 1);
        out.clear();
        b.on_bytes(&READ_FAULT, 720_000, &mut out);
        assert_eq!(out, [0x01, 0x03, 0x02, 0x00, 0x00, 0xB8, 0x44], "no fault");
        // Stop, then run again: accepted.
        out.clear();
        b.on_bytes(&STOP, 730_000, &mut out);
        assert_eq!(out, STOP);
        out.clear();
        b.on_bytes(&RUN_3000, 740_000, &mut out);
        assert_eq!(out, [0x01, 0x10, 0x20, 0x00, 0x00, 0x02, 0x4A, 0x08]);
        b.step(800_000);
        assert!(b.drive(1).unwrap().is_running());
    }

    #[test]
    fn fault_reset_acts_on_the_edge_and_leaves_a_persisting_fault() {
        let mut b = comm_lost_drive();
        let mut out = Vec::new();
        // The drive also has a fault whose cause persists (injected, e.g. overcurrent).
        b.inject(
            1,
            FaultInjection {
                fault_code: 0x0007,
                ..Default::default()
            },
        );
        b.on_bytes(&RESET, 700_000, &mut out);
        assert_eq!(out, RESET);
        out.clear();
        b.on_bytes(&READ_FAULT, 710_000, &mut out);
        assert_eq!(
            out,
            [0x01, 0x03, 0x02, 0x00, 0x07, 0xF9, 0x86],
            "0x0007 stays"
        );
        // The cause goes (a person fixed the drive); the comm-loss fault was reset.
        b.inject(1, FaultInjection::default());
        out.clear();
        b.on_bytes(&READ_FAULT, 720_000, &mut out);
        assert_eq!(out, [0x01, 0x03, 0x02, 0x00, 0x00, 0xB8, 0x44]);
        // A second comm loss; a reset value held in the control word is no edge.
        out.clear();
        b.on_bytes(&RUN_3000, 730_000, &mut out);
        b.step(1_400_000);
        assert_eq!(b.drive(1).unwrap().fault_code(), 0x0012);
        out.clear();
        b.on_bytes(&RESET, 1_410_000, &mut out);
        assert_eq!(
            b.drive(1).unwrap().fault_code(),
            0,
            "reset after the run command"
        );
        b.step(2_000_000);
        b.drive_mut(1).unwrap().fault_code = 0x0012;
        out.clear();
        b.on_bytes(&RESET, 2_010_000, &mut out);
        assert_eq!(out, RESET, "accepted");
        assert_eq!(
            b.drive(1).unwrap().fault_code(),
            0x0012,
            "7 -> 7 is no edge"
        );
        assert_eq!(b.drive(1).unwrap().resets, 2);
        out.clear();
        b.on_bytes(&STOP, 2_020_000, &mut out);
        b.on_bytes(&RESET, 2_030_000, &mut out);
        assert_eq!(b.drive(1).unwrap().fault_code(), 0);
    }

    #[test]
    fn steering_rate_limit_and_lag() {
        let mut n = SteerNode::new(SteerParams::default());
        let mut out = Vec::new();
        n.on_bytes(b"S6\rO\r", 0, &mut out);
        assert_eq!(out, b"\r\r");
        let map = n.params.map;
        let mut line = [0u8; slcan::MAX_LINE];
        let mut send = |n: &mut SteerNode, f: fieldctl_codecs::can::CanFrame, t: u64| {
            let k = slcan::encode_frame(&f, &mut line);
            let mut o = Vec::new();
            n.on_bytes(&line[..k], t, &mut o);
            assert_eq!(o, b"z\r");
        };
        send(&mut n, map.nmt(canopen::NMT_START, 0), 0);
        send(
            &mut n,
            map.position_command(0, 0x0F, 90f32.to_radians()).unwrap(),
            0,
        );
        send(&mut n, map.velocity_command(0, 0x0F, 1.0).unwrap(), 0);
        let mut t = 0;
        while t < 2_350_000 {
            t += 10_000;
            out.clear();
            n.step(t, &mut out);
            if t % 400_000 == 0 {
                send(&mut n, map.velocity_command(0, 0x0F, 1.0).unwrap(), t);
            }
        }
        let w = n.wheel(0);
        assert!(
            (w.angle_rad.to_degrees() - 90.0).abs() < 0.5,
            "{}",
            w.angle_rad.to_degrees()
        );
        assert!(w.speed_mps > 0.99 && w.speed_mps <= 1.0);
        // Halfway time gives half the angle.
        let mut n2 = SteerNode::new(SteerParams {
            comm_timeout_us: 0,
            ..SteerParams::default()
        });
        n2.on_bytes(b"S6\rO\r", 0, &mut Vec::new());
        send(&mut n2, map.nmt(canopen::NMT_START, 0), 0);
        send(
            &mut n2,
            map.position_command(1, 0x0F, 90f32.to_radians()).unwrap(),
            0,
        );
        n2.step(0, &mut out);
        n2.step(1_175_000, &mut out);
        assert!((n2.wheel(1).angle_rad.to_degrees() - 45.0).abs() < 0.5);
        // Halt holds the angle.
        send(
            &mut n2,
            map.position_command(1, 0x010F, 0.0).unwrap(),
            1_175_000,
        );
        n2.step(2_000_000, &mut out);
        assert!((n2.wheel(1).angle_rad.to_degrees() - 45.0).abs() < 0.5);
    }

    #[test]
    fn bitrate_refused_while_open() {
        let mut n = SteerNode::new(SteerParams::default());
        let mut out = Vec::new();
        n.on_bytes(b"O\rS6\rO\rS4\rt0010\rC\r", 0, &mut out);
        // O before S: error; S6 ok; O ok; S4 while open: error; frame: z; C ok.
        assert_eq!(out, b"\x07\r\r\x07z\r\r");
    }
}
