//! One emulated RTK receiver of a field (a sprayer's, or one per irrigator tower):
//! the scenario's receiver model (noise, fix schedule) in front of an emulator
//! writing real receiver bytes to the endpoint, directly or through the sensor link.
//!
//! Poses are in the navigation frame of the field's path A -> B (m, rad); the
//! receiver reports WGS-84 degrees, heading clockwise from north and the velocity
//! along it (m/s).

use super::config::FieldConfig;
use super::endpoint::Endpoint;
use super::{FieldClock, FieldError, outage_end};
use crate::models::{Link, RtkFix, RtkReceiver};
use crate::scenario::FixKind;
use fieldctl_codecs::gnss::FixQuality;
use fieldctl_emulators::gnss::{MAX_EPOCH_BYTES, RtkEmulator, Truth};
use rt_core::geodesy::{Enu, EnuFrame, NavFrame, true_deg_from_enu_heading};

/// A receiver, its endpoint and its sensor link.
pub(crate) struct RtkTower {
    /// The tower it rides on (0: the main tower, the sprayer's only receiver).
    pub tower: usize,
    pub endpoint: Endpoint,
    pub rx: RtkReceiver,
    pub emu: RtkEmulator,
    pub link: Link<Vec<u8>>,
    /// Every epoch goes through the sensor link (`sensor_link_delay`).
    pub delay: bool,
    /// Plant time of the last no-fix epoch, s.
    pub last_nofix_t: f64,
    /// Epochs written.
    pub epochs: u64,
    epoch_buf: Vec<u8>,
}

impl RtkTower {
    pub fn new(
        tower: usize,
        endpoint: Endpoint,
        rx: RtkReceiver,
        emu: RtkEmulator,
        link: Link<Vec<u8>>,
        delay: bool,
    ) -> Self {
        Self {
            tower,
            endpoint,
            rx,
            emu,
            link,
            delay,
            last_nofix_t: f64::NEG_INFINITY,
            epochs: 0,
            epoch_buf: vec![0u8; MAX_EPOCH_BYTES],
        }
    }

    /// The receiver's fix at plant time `t` of the true pose (x, y, heading), if one
    /// is due; while the schedule says no fix, a no-fix epoch every period (a real
    /// receiver keeps sending its sentences with empty fields).
    pub fn poll(&mut self, t: f64, x: f64, y: f64, heading: f64) -> Option<RtkFix> {
        match self.rx.poll(t, x, y, heading) {
            Some(f) => Some(f),
            None if self.rx.fix_at(t) == FixKind::None
                && t - self.last_nofix_t >= self.rx.period_s - 1e-9 =>
            {
                self.last_nofix_t = t;
                Some(RtkFix {
                    t,
                    x,
                    y,
                    heading,
                    fix: FixKind::None,
                })
            }
            None => None,
        }
    }

    /// Writes the epoch of fix `f` (ground speed `speed`, m/s) at plant time `t`:
    /// straight to the endpoint, or through the link when delayed or held by an outage.
    pub fn emit(
        &mut self,
        cfg: &FieldConfig,
        clock: &FieldClock,
        frames: &(EnuFrame, NavFrame),
        f: RtkFix,
        speed: f64,
        t: f64,
    ) -> Result<(), FieldError> {
        let q = quality_of(f.fix);
        self.emu.set_quality(q);
        self.emu.set_heading_quality(q);
        let truth = truth_of(&frames.0, &frames.1, f, speed)?;
        let when = clock.stamp(cfg, self.tower, f.t);
        if let Ok(n) = self.emu.epoch(&truth, when, &mut self.epoch_buf) {
            self.epochs += 1;
            let held = outage_end(cfg, self.tower, t);
            if self.delay || held.is_some() {
                self.link
                    .send_not_before(t, self.epoch_buf[..n].to_vec(), held.unwrap_or(t));
            } else {
                self.endpoint.send(&self.epoch_buf[..n]);
            }
        }
        Ok(())
    }

    /// Sends what the sensor link delivers by plant time `t`.
    pub fn flush(&mut self, t: f64) {
        while let Some((_, bytes)) = self.link.recv(t) {
            self.endpoint.send(&bytes);
        }
    }
}

/// The GGA fix quality of a scheduled fix kind.
fn quality_of(fix: FixKind) -> FixQuality {
    match fix {
        FixKind::Fixed => FixQuality::RtkFixed,
        FixKind::Float => FixQuality::RtkFloat,
        FixKind::None => FixQuality::NoFix,
    }
}

/// The receiver's view of a (noisy) pose: WGS-84 position, heading of travel in
/// degrees clockwise from north, velocity along it.
pub(crate) fn truth_of(
    enu: &EnuFrame,
    nav: &NavFrame,
    f: RtkFix,
    speed: f64,
) -> Result<Truth, FieldError> {
    let geo = |e: rt_core::geodesy::GeoError| FieldError::Geo(e.to_string());
    let p = nav.from_nav(f.x, f.y);
    let lla = enu.lla_from_enu(&Enu::new(p.e, p.n, 0.0)).map_err(geo)?;
    let h_enu = nav.enu_heading(f.heading).map_err(geo)?;
    let heading_deg = true_deg_from_enu_heading(h_enu).map_err(geo)?;
    Ok(Truth {
        lat_deg: lla.lat_deg(),
        lon_deg: lla.lon_deg(),
        height_m: lla.alt,
        heading_deg,
        pitch_deg: 0.0,
        vel_n_mps: speed * h_enu.sin(),
        vel_e_mps: speed * h_enu.cos(),
        vel_d_mps: 0.0,
    })
}
