//! RTDE codec: round trips of every package and every data type (property tests), and malformed
//! input (truncated, wrong size fields, unknown types, oversized, random bytes, a recipe over
//! 2048 bytes) that never panics and always yields a named error.

use proptest::prelude::*;
use ur_link::rtde::codec::{
    ClientPackage, ControllerPackage, FrameReader, MAX_RECIPE_NAMES, PROTOCOL_V1, PROTOCOL_V2,
    Recipe, RtdeError, TextMessage, UrVersion, resolve_types, split_package,
};
use ur_link::rtde::types::{RtdeType, Value};

fn value_of(t: RtdeType) -> BoxedStrategy<Value> {
    let f = || any::<f64>().prop_filter("NaN never round-trips by ==", |x| !x.is_nan());
    match t {
        RtdeType::Bool => any::<bool>().prop_map(Value::Bool).boxed(),
        RtdeType::Uint8 => any::<u8>().prop_map(Value::Uint8).boxed(),
        RtdeType::Uint32 => any::<u32>().prop_map(Value::Uint32).boxed(),
        RtdeType::Uint64 => any::<u64>().prop_map(Value::Uint64).boxed(),
        RtdeType::Int32 => any::<i32>().prop_map(Value::Int32).boxed(),
        RtdeType::Double => f().prop_map(Value::Double).boxed(),
        RtdeType::Vector3d => prop::array::uniform3(f()).prop_map(Value::Vector3d).boxed(),
        RtdeType::Vector6d => prop::array::uniform6(f()).prop_map(Value::Vector6d).boxed(),
        RtdeType::Vector6Int32 => prop::array::uniform6(any::<i32>())
            .prop_map(Value::Vector6Int32)
            .boxed(),
        RtdeType::Vector6Uint32 => prop::array::uniform6(any::<u32>())
            .prop_map(Value::Vector6Uint32)
            .boxed(),
    }
}

fn values() -> impl Strategy<Value = Vec<Value>> {
    prop::collection::vec(prop::sample::select(RtdeType::ALL.to_vec()), 1..40)
        .prop_flat_map(|types| types.into_iter().map(value_of).collect::<Vec<_>>())
}

fn name() -> impl Strategy<Value = String> {
    "[a-z_][a-z0-9_]{0,30}"
}

fn text() -> impl Strategy<Value = TextMessage> {
    ("[ -~]{0,200}", "[ -~]{0,40}", 0u8..4).prop_map(|(message, source, level)| TextMessage {
        message,
        source,
        level,
    })
}

fn client_package() -> impl Strategy<Value = ClientPackage> {
    prop_oneof![
        any::<u16>().prop_map(ClientPackage::RequestProtocolVersion),
        Just(ClientPackage::GetUrcontrolVersion),
        text().prop_map(ClientPackage::Text),
        (1.0f64..500.0, prop::collection::vec(name(), 1..40)).prop_map(|(f, names)| {
            ClientPackage::SetupOutputs {
                frequency: Some(f),
                names,
            }
        }),
        prop::collection::vec(name(), 1..40).prop_map(|names| ClientPackage::SetupInputs { names }),
        Just(ClientPackage::Start),
        Just(ClientPackage::Pause),
        (any::<u8>(), prop::collection::vec(any::<u8>(), 0..2000)).prop_map(|(id, payload)| {
            ClientPackage::Data {
                recipe_id: Some(id),
                payload,
            }
        }),
    ]
}

fn controller_package() -> impl Strategy<Value = ControllerPackage> {
    let types = prop::collection::vec(
        prop::sample::select(RtdeType::ALL.to_vec()).prop_map(|t| t.name().to_string()),
        1..40,
    );
    prop_oneof![
        any::<bool>().prop_map(ControllerPackage::ProtocolVersionAccepted),
        any::<[u32; 4]>().prop_map(|v| ControllerPackage::UrcontrolVersion(UrVersion {
            major: v[0],
            minor: v[1],
            bugfix: v[2],
            build: v[3]
        })),
        text().prop_map(ControllerPackage::Text),
        (any::<u8>(), types.clone()).prop_map(|(id, types)| ControllerPackage::SetupOutputsReply {
            recipe_id: Some(id),
            types
        }),
        (any::<u8>(), types).prop_map(|(id, types)| ControllerPackage::SetupInputsReply {
            recipe_id: Some(id),
            types
        }),
        any::<bool>().prop_map(ControllerPackage::StartAccepted),
        any::<bool>().prop_map(ControllerPackage::PauseAccepted),
        (any::<u8>(), prop::collection::vec(any::<u8>(), 0..2000)).prop_map(|(id, payload)| {
            ControllerPackage::Data {
                recipe_id: Some(id),
                payload,
            }
        }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, failure_persistence: None, ..ProptestConfig::default() })]

    #[test]
    fn every_data_type_round_trips_through_a_recipe(vals in values(), id in any::<u8>(), v1 in any::<bool>()) {
        let version = if v1 { PROTOCOL_V1 } else { PROTOCOL_V2 };
        let names: Vec<String> = (0..vals.len()).map(|i| format!("f{i}")).collect();
        let recipe = Recipe::new(id, names, vals.iter().map(Value::rtde_type).collect());
        let mut buf = vec![0u8; recipe.package_len(version)];
        let n = recipe.encode(version, &vals, &mut buf).unwrap();
        prop_assert_eq!(n, buf.len());
        let (t, payload, size) = split_package(&buf).unwrap();
        prop_assert_eq!((t, size), (b'U', n));
        let values = if version == PROTOCOL_V2 {
            prop_assert_eq!(payload[0], id);
            &payload[1..]
        } else {
            payload
        };
        let mut out = vec![Value::Bool(false); vals.len()];
        recipe.decode_values(values, &mut out).unwrap();
        prop_assert_eq!(out, vals);
    }

    #[test]
    fn every_client_package_round_trips(p in client_package()) {
        let mut buf = Vec::new();
        p.encode(PROTOCOL_V2, &mut buf).unwrap();
        let (t, payload, size) = split_package(&buf).unwrap();
        prop_assert_eq!(size, buf.len());
        prop_assert_eq!(ClientPackage::decode(t, payload, PROTOCOL_V2).unwrap(), p);
    }

    #[test]
    fn every_controller_package_round_trips(p in controller_package()) {
        let mut buf = Vec::new();
        p.encode(PROTOCOL_V2, &mut buf).unwrap();
        let (t, payload, _) = split_package(&buf).unwrap();
        prop_assert_eq!(ControllerPackage::decode(t, payload, PROTOCOL_V2).unwrap(), p);
    }

    #[test]
    fn random_bytes_never_panic_and_errors_are_named(bytes in prop::collection::vec(any::<u8>(), 0..3000), v1 in any::<bool>()) {
        let version = if v1 { PROTOCOL_V1 } else { PROTOCOL_V2 };
        let mut reader = FrameReader::new();
        let mut src = &bytes[..];
        loop {
            match reader.read_package(&mut src) {
                Ok((t, payload)) => {
                    let _ = ClientPackage::decode(t, payload, version);
                    let _ = ControllerPackage::decode(t, payload, version);
                    let recipe = Recipe::new(1, vec!["a".into(), "b".into()], vec![RtdeType::Vector6d, RtdeType::Int32]);
                    let mut out = [Value::Bool(false); 2];
                    if let Err(e) = recipe.decode_values(payload, &mut out) {
                        prop_assert!(!e.to_string().is_empty());
                    }
                }
                Err(RtdeError::Closed) => break,
                Err(e) => {
                    prop_assert!(!e.to_string().is_empty());
                    let corrupt = matches!(e, RtdeError::SizeTooSmall { .. });
                    if corrupt { break; }
                }
            }
        }
    }

    #[test]
    fn truncated_packages_are_reported_not_misread(p in client_package(), cut in 0usize..100) {
        let mut buf = Vec::new();
        p.encode(PROTOCOL_V2, &mut buf).unwrap();
        let keep = buf.len().saturating_sub(1 + cut % buf.len().max(1));
        let truncated = matches!(split_package(&buf[..keep]), Err(RtdeError::Truncated { .. }));
        prop_assert!(truncated);
    }
}

#[test]
fn malformed_packages_give_named_errors() {
    // Size field below the header.
    assert_eq!(
        split_package(&[0, 2, b'V']).unwrap_err(),
        RtdeError::SizeTooSmall { size: 2 }
    );
    // Unknown type.
    assert_eq!(
        ClientPackage::decode(b'X', &[], PROTOCOL_V2).unwrap_err(),
        RtdeError::UnknownType(b'X')
    );
    // Wrong payload size for a fixed-size package.
    assert_eq!(
        ClientPackage::decode(b'V', &[0, 2, 0], PROTOCOL_V2).unwrap_err(),
        RtdeError::PayloadSize {
            ptype: 'V',
            expected: 2,
            got: 3
        }
    );
    assert_eq!(
        ControllerPackage::decode(b'v', &[0; 15], PROTOCOL_V2).unwrap_err(),
        RtdeError::PayloadSize {
            ptype: 'v',
            expected: 16,
            got: 15
        }
    );
    // Setup outputs without its frequency.
    assert!(matches!(
        ClientPackage::decode(b'O', &[0; 4], PROTOCOL_V2),
        Err(RtdeError::Truncated { need: 8, .. })
    ));
    // A recipe over 2048 bytes, both ways.
    let names: Vec<String> = (0..200)
        .map(|i| format!("output_double_register_{i}"))
        .collect();
    let mut buf = Vec::new();
    let e = ClientPackage::SetupInputs {
        names: names.clone(),
    }
    .encode(PROTOCOL_V2, &mut buf)
    .unwrap_err();
    assert!(matches!(e, RtdeError::RecipeTooLong { bytes } if bytes > MAX_RECIPE_NAMES));
    let long = names.join(",");
    assert!(matches!(
        ClientPackage::decode(b'I', long.as_bytes(), PROTOCOL_V2),
        Err(RtdeError::RecipeTooLong { .. })
    ));
    // Oversized package.
    let payload = vec![0u8; 70_000];
    let e = ClientPackage::Data {
        recipe_id: Some(1),
        payload,
    }
    .encode(PROTOCOL_V2, &mut buf)
    .unwrap_err();
    assert!(matches!(e, RtdeError::Oversized { .. }));
    // Not UTF-8.
    assert_eq!(
        ClientPackage::decode(b'I', &[0xff, 0xfe], PROTOCOL_V2).unwrap_err(),
        RtdeError::NotUtf8('I')
    );
    // Data of the wrong length for the recipe.
    let r = Recipe::new(1, vec!["actual_q".into()], vec![RtdeType::Vector6d]);
    let mut out = [Value::Bool(false)];
    assert_eq!(
        r.decode_values(&[0; 47], &mut out).unwrap_err(),
        RtdeError::PayloadSize {
            ptype: 'U',
            expected: 48,
            got: 47
        }
    );
    // Wrong value type for the recipe.
    let mut frame = [0u8; 64];
    assert!(matches!(
        r.encode(PROTOCOL_V2, &[Value::Double(1.0)], &mut frame),
        Err(RtdeError::TypeMismatch { index: 0, .. })
    ));
}

#[test]
fn not_found_and_in_use_are_named_errors_listing_the_fields() {
    let names: Vec<String> = ["timestamp", "bogus", "input_int_register_24"]
        .map(String::from)
        .to_vec();
    let e = resolve_types(&names, &["DOUBLE", "NOT_FOUND", "INT32"].map(String::from)).unwrap_err();
    assert_eq!(e, RtdeError::NotFound("bogus".into()));
    let e = resolve_types(&names, &["DOUBLE", "INT32", "IN_USE"].map(String::from)).unwrap_err();
    assert_eq!(e, RtdeError::InUse("input_int_register_24".into()));
    assert!(e.to_string().contains("another"));
    let ok = resolve_types(&names[..1], &["DOUBLE".into()]).unwrap();
    assert_eq!(ok, vec![RtdeType::Double]);
}

#[test]
fn protocol_v1_layouts() {
    // v1 setup outputs: names only; reply: types only; data: no recipe id; text: level first.
    let mut buf = Vec::new();
    ClientPackage::SetupOutputs {
        frequency: None,
        names: vec!["timestamp".into()],
    }
    .encode(PROTOCOL_V1, &mut buf)
    .unwrap();
    assert_eq!(&buf[3..], b"timestamp");
    let (t, p, _) = split_package(&buf).unwrap();
    assert_eq!(
        ClientPackage::decode(t, p, PROTOCOL_V1).unwrap(),
        ClientPackage::SetupOutputs {
            frequency: None,
            names: vec!["timestamp".into()]
        }
    );
    let mut buf = Vec::new();
    ControllerPackage::Text(TextMessage {
        message: "hello".into(),
        source: String::new(),
        level: 3,
    })
    .encode(PROTOCOL_V1, &mut buf)
    .unwrap();
    assert_eq!(&buf[3..], b"\x03hello");
}

#[test]
fn ur_rtde_first_bytes_and_trailing_comma() {
    // The first bytes ur_rtde sends (its handshake's first package): size 5, 'V', version 2.
    let mut buf = Vec::new();
    ClientPackage::RequestProtocolVersion(2)
        .encode(PROTOCOL_V2, &mut buf)
        .unwrap();
    assert_eq!(buf, [0x00, 0x05, 0x56, 0x00, 0x02]);
    // ur_rtde's output setup ends its name list with a comma.
    let mut p = 500.0f64.to_be_bytes().to_vec();
    p.extend_from_slice(b"timestamp,actual_q,");
    match ClientPackage::decode(b'O', &p, PROTOCOL_V2).unwrap() {
        ClientPackage::SetupOutputs { frequency, names } => {
            assert_eq!(frequency, Some(500.0));
            assert_eq!(names, ["timestamp", "actual_q"]);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn frame_reader_reassembles_packages_split_across_reads() {
    let mut stream = Vec::new();
    for k in 0..50u16 {
        ClientPackage::RequestProtocolVersion(k)
            .encode(PROTOCOL_V2, &mut stream)
            .unwrap();
        ClientPackage::Data {
            recipe_id: Some(1),
            payload: vec![k as u8; 97],
        }
        .encode(PROTOCOL_V2, &mut stream)
        .unwrap();
    }
    /// Yields the stream 7 bytes at a time.
    struct Dribble<'a>(&'a [u8]);
    impl std::io::Read for Dribble<'_> {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            let n = self.0.len().min(7).min(buf.len());
            buf[..n].copy_from_slice(&self.0[..n]);
            self.0 = &self.0[n..];
            Ok(n)
        }
    }
    let mut src = Dribble(&stream);
    let mut r = FrameReader::new();
    for k in 0..50u16 {
        let (t, p) = r.read_package(&mut src).unwrap();
        assert_eq!(
            ClientPackage::decode(t, p, PROTOCOL_V2).unwrap(),
            ClientPackage::RequestProtocolVersion(k)
        );
        let (t, p) = r.read_package(&mut src).unwrap();
        assert_eq!((t, p.len(), p[1]), (b'U', 98, k as u8));
    }
    assert_eq!(r.read_package(&mut src).unwrap_err(), RtdeError::Closed);
}

#[test]
fn a_lagging_reader_gets_the_newest_data_package_and_the_skip_count() {
    let recipe = Recipe::new(1, vec!["timestamp".into()], vec![RtdeType::Double]);
    let mut stream = Vec::new();
    for k in 0..5 {
        let mut pkg = [0u8; 64];
        let n = recipe
            .encode(PROTOCOL_V2, &[Value::Double(k as f64)], &mut pkg)
            .unwrap();
        stream.extend_from_slice(&pkg[..n]);
    }
    ControllerPackage::Text(TextMessage {
        message: "hi".into(),
        source: "sim".into(),
        level: 3,
    })
    .encode(PROTOCOL_V2, &mut stream)
    .unwrap();
    let mut src = &stream[..];
    let mut r = FrameReader::new();
    let (t, payload, skipped) = r.read_newest(&mut src, b'U').unwrap();
    assert_eq!((t, skipped), (b'U', 4));
    let mut out = [Value::Bool(false)];
    recipe.decode_values(&payload[1..], &mut out).unwrap();
    assert_eq!(out[0], Value::Double(4.0));
    // The text message after the backlog is still there, in order.
    let (t, _, skipped) = r.read_newest(&mut src, b'U').unwrap();
    assert_eq!((t, skipped), (b'M', 0));
}
