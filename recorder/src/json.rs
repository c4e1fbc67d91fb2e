//! JSON of every message type and its JSON Schema (draft 2020-12), for the `/<rel>`
//! channels Foxglove plots without a plugin.
//!
//! Field names are those of the Rust structs (units in the names: `_ns`, `_ms`,
//! `_deg`, `_hz`, `_m`); an enum code `x` also appears as `x_name` (its variant name,
//! `unknown(<code>)` for an unknown code); only the valid entries of a counted array
//! (`count`, `n_towers`) are written; `_reserved` padding is left out; a non-finite
//! float is `null`. A few derived values help plotting: the stop reason as text,
//! heartbeat health flags as text, per drive and wheel the sensor-to-ack latency
//! (`ack_latency_ms`: `ack_mono_ns - acked_source_mono_ns`).
//!
//! [`codec`] finds the encoder of a type by its iceoryx2 type name; a type without
//! one (e.g. a newer message) is still recorded raw, just without a JSON twin.

use fieldctl_ipc::msg::*;
use fieldctl_ipc::wire::Wire;
use serde_json::{Map, Value, json};

/// A struct as a JSON object and its JSON Schema.
pub trait ToJson: Default {
    fn to_json(&self) -> Value;
    fn schema() -> Value;
}

/// One field's value and schema.
pub trait JsonScalar {
    fn json(&self) -> Value;
    fn schema() -> Value;
}

macro_rules! int_scalar {
    ($($t:ty),*) => {$(
        impl JsonScalar for $t {
            fn json(&self) -> Value { json!(*self) }
            fn schema() -> Value { json!({"type": "integer"}) }
        }
    )*};
}
int_scalar!(u8, u16, u32, u64, i16);

/// A float; NaN and infinities (unknown values) become `null`.
pub fn float(v: f64) -> Value {
    serde_json::Number::from_f64(v).map_or(Value::Null, Value::Number)
}

impl JsonScalar for f64 {
    fn json(&self) -> Value {
        float(*self)
    }
    fn schema() -> Value {
        json!({"type": ["number", "null"]})
    }
}

impl JsonScalar for f32 {
    fn json(&self) -> Value {
        float(f64::from(*self))
    }
    fn schema() -> Value {
        <f64 as JsonScalar>::schema()
    }
}

impl JsonScalar for String {
    fn json(&self) -> Value {
        Value::String(self.clone())
    }
    fn schema() -> Value {
        json!({"type": "string"})
    }
}

/// Byte arrays (the safety state's signature) as lowercase hex.
impl<const N: usize> JsonScalar for [u8; N] {
    fn json(&self) -> Value {
        Value::String(self.iter().map(|b| format!("{b:02x}")).collect())
    }
    fn schema() -> Value {
        json!({"type": "string", "contentEncoding": "base16"})
    }
}

fn schema_of<T: JsonScalar>(_: &T) -> Value {
    T::schema()
}

fn list_schema<E: ToJson>(_: &[E]) -> Value {
    json!({"type": "array", "items": E::schema()})
}

/// The variant name of a `u8` code of `E`.
pub trait CodeName {
    fn name_of(code: u8) -> String;
    fn names() -> Vec<&'static str>;
}

macro_rules! code_name {
    ($($e:ty),*) => {$(
        impl CodeName for $e {
            fn name_of(code: u8) -> String {
                <$e>::try_from(code).map_or_else(|_| format!("unknown({code})"), |v| v.as_str().to_owned())
            }
            fn names() -> Vec<&'static str> {
                <$e>::ALL.iter().map(|v| v.as_str()).collect()
            }
        }
    )*};
}
code_name!(
    FixQuality,
    ReceiverTimeBase,
    EpochSource,
    Direction,
    SafetyMode,
    StopReason,
    Role,
    KernelMode,
    HistogramKind
);

fn enum_schema<E: CodeName>() -> Value {
    let names = E::names().join(", ");
    json!({"type": "string", "description": format!("one of {names}, or unknown(<code>)")})
}

/// `$t`'s JSON: `plain` fields as they are, `codes` with their `_name`, `lists` the
/// valid entries (a fn giving the slice), `derived` values computed from the message.
macro_rules! json_struct {
    ($t:ty {
        plain: [$($p:ident),* $(,)?],
        codes: [$($c:ident : $e:ty),* $(,)?],
        lists: [$($l:ident : $lf:expr),* $(,)?],
        derived: [$($x:ident : $xt:ty = $xf:expr),* $(,)?] $(,)?
    }) => {
        impl ToJson for $t {
            fn to_json(&self) -> Value {
                let mut m = Map::new();
                $( m.insert(stringify!($p).into(), JsonScalar::json(&self.$p)); )*
                $(
                    m.insert(stringify!($c).into(), JsonScalar::json(&self.$c));
                    m.insert(concat!(stringify!($c), "_name").into(),
                             Value::String(<$e as CodeName>::name_of(self.$c)));
                )*
                $( m.insert(stringify!($l).into(),
                            Value::Array(($lf)(self).iter().map(ToJson::to_json).collect())); )*
                $( m.insert(stringify!($x).into(), JsonScalar::json(&(($xf)(self) as $xt))); )*
                Value::Object(m)
            }
            fn schema() -> Value {
                let d = <$t as Default>::default();
                let mut props = Map::new();
                $( props.insert(stringify!($p).into(), schema_of(&d.$p)); )*
                $(
                    props.insert(stringify!($c).into(), schema_of(&d.$c));
                    props.insert(concat!(stringify!($c), "_name").into(), enum_schema::<$e>());
                )*
                $( props.insert(stringify!($l).into(), list_schema(($lf)(&d))); )*
                $( props.insert(stringify!($x).into(), <$xt as JsonScalar>::schema()); )*
                let _ = &d;
                json!({"type": "object", "properties": Value::Object(props)})
            }
        }
    };
}

fn ms_between(later_ns: u64, earlier_ns: u64) -> f64 {
    if later_ns == 0 || earlier_ns == 0 {
        return f64::NAN; // no ack yet / no source stamp
    }
    (later_ns as f64 - earlier_ns as f64) / 1e6
}

fn stop_text(reason: u8, detail: u32) -> String {
    StopText { reason, detail }.to_string()
}

fn health_text(bits: u32) -> String {
    const NAMES: [(u32, &str); 14] = [
        (health::OK, "ok"),
        (health::DEGRADED, "degraded"),
        (health::RT_DEGRADED, "rt_degraded"),
        (health::OVERRUN, "overrun"),
        (health::STALE_INPUT, "stale_input"),
        (health::DEVICE_FAULT, "device_fault"),
        (health::STOPPING, "stopping"),
        (health::FORGED_SAFETY, "forged_safety"),
        (health::FORGED_INPUT, "forged_input"),
        (health::LATE_SETPOINT, "late_setpoint"),
        (health::IMPLAUSIBLE_INPUT, "implausible_input"),
        (health::PEER_TAKEOVER, "peer_takeover"),
        (health::DROPPING_INPUT, "dropping_input"),
        (health::CLOCK_AHEAD, "clock_ahead"),
    ];
    let v: Vec<&str> = NAMES
        .iter()
        .filter(|(b, _)| bits & b != 0)
        .map(|(_, n)| *n)
        .collect();
    v.join("|")
}

fn trace_towers(m: &CycleTrace) -> &[SampleRef] {
    &m.towers[..usize::from(m.n_towers).min(MAX_TOWERS)]
}

fn trace_buses(m: &CycleTrace) -> &[SampleRef] {
    &m.drive_status[..usize::from(m.n_buses).min(MAX_DRIVE_BUSES)]
}

fn cmd_wheels(m: &SteeringCommand) -> &[WheelSetpoint] {
    &m.wheels
}
fn status_wheels(m: &SteeringStatus) -> &[WheelFeedback] {
    &m.wheels
}

json_struct!(RtkSample {
    plain: [seq, epoch_mono_ns, receive_mono_ns, publish_mono_ns, receiver_time_ms, lat_deg,
            lon_deg, height_m, heading_deg, hdop, heading_std_deg, tower_id, receiver_id,
            satellites, heading_valid],
    codes: [fix_quality: FixQuality, time_base: ReceiverTimeBase, epoch_source: EpochSource],
    lists: [],
    derived: [link_ms: f64 = |m: &RtkSample| ms_between(m.receive_mono_ns, m.epoch_mono_ns)],
});
json_struct!(ImuSample {
    plain: [
        seq,
        receive_mono_ns,
        roll_deg,
        pitch_deg,
        yaw_deg,
        roll_rate_dps,
        pitch_rate_dps,
        yaw_rate_dps,
        imu_id,
        valid
    ],
    codes: [],
    lists: [],
    derived: [],
});
json_struct!(DriveSetpoint {
    plain: [source_mono_ns, freq_hz, drive_id, slave_addr, run],
    codes: [direction: Direction], lists: [], derived: [],
});
json_struct!(DriveCommand {
    plain: [seq, issued_mono_ns, safety_epoch, count],
    codes: [], lists: [drives: DriveCommand::active], derived: [],
});
json_struct!(DriveFeedback {
    plain: [ack_mono_ns, acked_source_mono_ns, acked_cmd_seq, read_mono_ns, actual_freq_hz,
            status_word, fault_code, drive_id, slave_addr, online, protection, acked_run],
    codes: [direction: Direction], lists: [],
    derived: [ack_latency_ms: f64 =
        |m: &DriveFeedback| ms_between(m.ack_mono_ns, m.acked_source_mono_ns)],
});
json_struct!(DriveStatus {
    plain: [seq, publish_mono_ns, late_setpoints, late_acks, count],
    codes: [], lists: [drives: DriveStatus::active], derived: [],
});
json_struct!(WheelSetpoint {
    plain: [angle_rad, speed_mps, hold],
    codes: [],
    lists: [],
    derived: [],
});
json_struct!(SteeringCommand {
    plain: [seq, issued_mono_ns, source_mono_ns, safety_epoch],
    codes: [], lists: [wheels: cmd_wheels], derived: [],
});
json_struct!(WheelFeedback {
    plain: [ack_mono_ns, acked_source_mono_ns, angle_rad, speed_mps, fault_code, online,
            acked_run],
    codes: [], lists: [],
    derived: [ack_latency_ms: f64 =
        |m: &WheelFeedback| ms_between(m.ack_mono_ns, m.acked_source_mono_ns)],
});
json_struct!(SteeringStatus {
    plain: [seq, publish_mono_ns, late_setpoints, late_acks], codes: [],
    lists: [wheels: status_wheels], derived: [],
});
json_struct!(PumpCommand {
    plain: [seq, issued_mono_ns, source_mono_ns, safety_epoch, duty, on],
    codes: [],
    lists: [],
    derived: [],
});
json_struct!(PumpStatus {
    plain: [
        seq,
        ack_mono_ns,
        acked_source_mono_ns,
        fault_code,
        running,
        online
    ],
    codes: [],
    lists: [],
    derived: [],
});
json_struct!(SafetyState {
    plain: [seq, issued_mono_ns, epoch, detail, issuer_id, latched, fault_reset_seq, signature],
    codes: [mode: SafetyMode, reason: StopReason, issuer_role: Role], lists: [],
    derived: [reason_text: String = |m: &SafetyState| stop_text(m.reason, m.detail)],
});
json_struct!(Heartbeat {
    plain: [seq, mono_ns, health, pid, instance_id, auth_refused, auth_stale],
    codes: [role: Role], lists: [],
    derived: [health_text: String = |m: &Heartbeat| health_text(m.health),
              auth_topic: String = |m: &Heartbeat| fieldctl_ipc::mac::topic_str(&m.auth_topic).to_owned()],
});
json_struct!(TowerStatus {
    plain: [sample_age_ms, lateral_error_m, heading_error_rad, sync_error_m, cmd_speed_mps,
            fresh, stop_sync_mm],
    codes: [fix_quality: FixQuality], lists: [], derived: [],
});
json_struct!(KernelStatus {
    plain: [seq, mono_ns, cycle_count, overruns, missed_periods, safety_epoch, plant_time_ms,
            stop_detail, period_us, n_towers, machine, job_state, pending_detail, route_done_m,
            route_total_m, speed_mps],
    codes: [mode: KernelMode, stop_reason: StopReason, pending_reason: StopReason],
    lists: [towers: KernelStatus::active_towers],
    derived: [stop_text: String = |m: &KernelStatus| stop_text(m.stop_reason, m.stop_detail)],
});
json_struct!(HistogramSummary {
    plain: [count, min_ns, p50_ns, p90_ns, p99_ns, p999_ns, max_ns, mean_ns, saturated],
    codes: [kind: HistogramKind], lists: [], derived: [],
});
json_struct!(LatencySnapshot {
    plain: [seq, mono_ns, interval_start_mono_ns, total_cycles, total_overruns,
            total_missed_periods, count],
    codes: [role: Role], lists: [hists: LatencySnapshot::active], derived: [],
});
json_struct!(RecorderStatus {
    plain: [seq, mono_ns, bytes_written, messages, dropped, write_errors, segment_index,
            segments_deleted, channels, state],
    codes: [], lists: [],
    derived: [file: String = |m: &RecorderStatus| m.file_name()],
});

json_struct!(SampleRef {
    plain: [seq, stamp_mono_ns],
    codes: [],
    lists: [],
    derived: [],
});
json_struct!(CycleTrace {
    plain: [seq, wake_mono_ns, check_mono_ns, issued_mono_ns, forged_at_mono_ns, stopping,
            n_towers, n_buses],
    codes: [],
    lists: [towers: trace_towers, drive_status: trace_buses],
    derived: [safety_seq: u64 = |m: &CycleTrace| m.safety.seq,
              steering_seq: u64 = |m: &CycleTrace| m.steering.seq],
});

/// How one message type is written as JSON.
#[derive(Debug)]
pub struct Codec {
    /// `T::type_name()`, the versioned iceoryx2 name.
    pub type_name: fn() -> &'static str,
    /// The JSON of the message these bytes are (`None`: wrong length).
    pub to_json: fn(&[u8]) -> Option<Value>,
    /// The JSON Schema of [`Codec::to_json`]'s output, with `$schema` and `title`.
    pub schema: fn() -> Value,
    /// The sample's own publish stamp (CLOCK_MONOTONIC ns), 0 if it has none.
    pub publish_mono_ns: fn(&[u8]) -> u64,
}

fn encode<T: Wire + ToJson>(b: &[u8]) -> Option<Value> {
    T::from_bytes(b).ok().map(|m| m.to_json())
}

fn top_schema<T: Wire + ToJson>() -> Value {
    let mut s = T::schema();
    if let Value::Object(m) = &mut s {
        m.insert(
            "$schema".into(),
            json!("https://json-schema.org/draft/2020-12/schema"),
        );
        m.insert("title".into(), json!(<T as Wire>::type_name()));
    }
    s
}

macro_rules! codecs {
    ($($t:ty => $stamp:ident),* $(,)?) => {
        &[$(Codec {
            type_name: <$t as Wire>::type_name,
            to_json: encode::<$t>,
            schema: top_schema::<$t>,
            publish_mono_ns: |b| <$t>::from_bytes(b).map_or(0, |m| m.$stamp),
        }),*]
    };
}

static CODECS: &[Codec] = codecs!(
    RtkSample => publish_mono_ns,
    ImuSample => receive_mono_ns,
    DriveCommand => issued_mono_ns,
    DriveStatus => publish_mono_ns,
    SteeringCommand => issued_mono_ns,
    SteeringStatus => publish_mono_ns,
    PumpCommand => issued_mono_ns,
    PumpStatus => ack_mono_ns,
    SafetyState => issued_mono_ns,
    Heartbeat => mono_ns,
    KernelStatus => mono_ns,
    LatencySnapshot => mono_ns,
    RecorderStatus => mono_ns,
    CycleTrace => issued_mono_ns,
);

/// The JSON encoder of the message type named `type_name` (`fieldctl.RtkSample.v2`).
pub fn codec(type_name: &str) -> Option<&'static Codec> {
    CODECS.iter().find(|c| (c.type_name)() == type_name)
}

/// Every codec (tests, docs).
pub fn codecs() -> &'static [Codec] {
    CODECS
}

#[cfg(test)]
mod tests;
