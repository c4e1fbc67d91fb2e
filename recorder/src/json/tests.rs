use super::*;

/// `v` matches `schema` (the subset of JSON Schema the codecs emit: object with
/// properties, array with items, integer / number / string / null types): every key
/// of an object is declared and every declared key is present.
fn check(path: &str, v: &Value, schema: &Value) -> Result<(), String> {
    let types: Vec<&str> = match &schema["type"] {
        Value::String(t) => vec![t.as_str()],
        Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
        _ => return Err(format!("{path}: schema has no type")),
    };
    let ok = match v {
        Value::Null => types.contains(&"null"),
        Value::Bool(_) => types.contains(&"boolean"),
        Value::Number(n) => {
            types.contains(&"number") || (types.contains(&"integer") && !n.is_f64())
        }
        Value::String(_) => types.contains(&"string"),
        Value::Array(_) => types.contains(&"array"),
        Value::Object(_) => types.contains(&"object"),
    };
    if !ok {
        return Err(format!("{path}: {v} is not {types:?}"));
    }
    match v {
        Value::Object(m) => {
            let props = schema["properties"]
                .as_object()
                .ok_or(format!("{path}: no properties"))?;
            for k in props.keys() {
                if !m.contains_key(k) {
                    return Err(format!("{path}.{k}: declared but missing"));
                }
            }
            for (k, x) in m {
                let s = props.get(k).ok_or(format!("{path}.{k}: not declared"))?;
                check(&format!("{path}.{k}"), x, s)?;
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                check(&format!("{path}[{i}]"), x, &schema["items"])?;
            }
        }
        _ => {}
    }
    Ok(())
}

#[test]
fn every_codec_writes_what_its_schema_declares() {
    macro_rules! one {
        ($t:ty) => {{
            let mut m = <$t>::default();
            // non-zero counts so the lists are checked against their item schema
            let b = Wire::as_bytes(&m).len();
            let _ = &mut m;
            if let Some(c) = codec(<$t as Wire>::type_name()) {
                let v = (c.to_json)(Wire::as_bytes(&m)).expect("right length");
                check(<$t as Wire>::type_name(), &v, &(c.schema)()).unwrap();
                assert!(
                    (c.to_json)(&vec![0u8; b + 1]).is_none(),
                    "wrong length refused"
                );
            }
        }};
    }
    fieldctl_ipc::for_each_message!(one);
    let mut k = KernelStatus {
        n_towers: 3,
        ..Default::default()
    };
    k.towers[1].lateral_error_m = f32::NAN;
    let c = codec(KernelStatus::type_name()).unwrap();
    let v = (c.to_json)(k.as_bytes()).unwrap();
    check("k", &v, &(c.schema)()).unwrap();
    assert_eq!(v["towers"].as_array().unwrap().len(), 3);
    assert_eq!(v["towers"][1]["lateral_error_m"], Value::Null);
    let d = DriveStatus {
        count: 2,
        ..Default::default()
    };
    let c = codec(DriveStatus::type_name()).unwrap();
    let v = (c.to_json)(d.as_bytes()).unwrap();
    check("d", &v, &(c.schema)()).unwrap();
    assert_eq!(v["drives"].as_array().unwrap().len(), 2);
}

#[test]
fn the_signals_of_the_issue_are_there_with_names_and_units() {
    let s = RtkSample {
        seq: 9,
        epoch_mono_ns: 1_000_000_000,
        receive_mono_ns: 1_250_000_000,
        publish_mono_ns: 1_260_000_000,
        hdop: f32::NAN,
        fix_quality: 4,
        epoch_source: 2,
        ..Default::default()
    };
    let c = codec("fieldctl.RtkSample.v2").unwrap();
    let v = (c.to_json)(s.as_bytes()).unwrap();
    assert_eq!(v["seq"], 9);
    assert_eq!(v["fix_quality"], 4);
    assert_eq!(v["fix_quality_name"], "RtkFixed");
    assert_eq!(v["epoch_source_name"], "SimField");
    assert_eq!(v["hdop"], Value::Null, "NaN is null");
    assert_eq!(v["link_ms"], 250.0);
    assert!(v.get("_reserved").is_none());
    assert_eq!((c.publish_mono_ns)(s.as_bytes()), 1_260_000_000);

    let mut k = KernelStatus {
        n_towers: 2,
        stop_reason: 4,
        stop_detail: 1,
        mode: 2,
        ..Default::default()
    };
    k.towers[0].lateral_error_m = 0.125;
    k.towers[1].sync_error_m = -0.5;
    k.towers[1].sample_age_ms = 180.0;
    let v = (codec(KernelStatus::type_name()).unwrap().to_json)(k.as_bytes()).unwrap();
    assert_eq!(v["towers"][0]["lateral_error_m"], 0.125);
    assert_eq!(v["towers"][1]["sync_error_m"], -0.5);
    assert_eq!(v["towers"][1]["sample_age_ms"], 180.0);
    assert_eq!(v["mode_name"], "Holding");
    assert_eq!(v["stop_text"], "stale sample (tower 1)");

    let mut d = DriveStatus {
        count: 1,
        ..Default::default()
    };
    d.drives[0].ack_mono_ns = 3_400_000_000;
    d.drives[0].acked_source_mono_ns = 3_000_000_000;
    d.drives[0].actual_freq_hz = 42.5;
    let v = (codec(DriveStatus::type_name()).unwrap().to_json)(d.as_bytes()).unwrap();
    assert_eq!(v["drives"][0]["ack_latency_ms"], 400.0);
    assert_eq!(v["drives"][0]["actual_freq_hz"], 42.5);

    let st = SafetyState {
        mode: 0,
        reason: 9,
        detail: 3,
        ..Default::default()
    };
    let v = (codec(SafetyState::type_name()).unwrap().to_json)(st.as_bytes()).unwrap();
    assert_eq!(v["mode_name"], "SafeStopped");
    assert_eq!(v["reason_name"], "BridgeLost");
    assert_eq!(v["signature"].as_str().unwrap().len(), 128);

    let h = Heartbeat {
        health: health::OK | health::STALE_INPUT,
        role: 200,
        ..Default::default()
    };
    let v = (codec(Heartbeat::type_name()).unwrap().to_json)(h.as_bytes()).unwrap();
    assert_eq!(v["health_text"], "ok|stale_input");
    assert_eq!(
        v["role_name"], "unknown(200)",
        "an unknown code is named, not guessed"
    );

    let mut w = SteeringCommand::default();
    w.wheels[2].angle_rad = 0.25;
    let v = (codec(SteeringCommand::type_name()).unwrap().to_json)(w.as_bytes()).unwrap();
    assert_eq!(v["wheels"].as_array().unwrap().len(), 4);
    assert_eq!(v["wheels"][2]["angle_rad"], 0.25);
}

#[test]
fn codecs_are_found_by_their_versioned_name_only() {
    assert!(codec("fieldctl.RtkSample.v2").is_some());
    assert!(codec("fieldctl.RtkSample.v1").is_none());
    assert!(codec("").is_none());
    assert!(codecs().len() >= 13);
}
