//! The simulator's RTDE server seen by a client: recipes of standard names at any allowed
//! frequency, `NOT_FOUND`, `IN_USE` across connections, several input recipes on one connection,
//! pause and start, and protocol v1.

use std::io::Write;
use std::net::{IpAddr, Ipv4Addr, SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use sim::{SimController, SimOptions};
use ur_link::rtde::client::RtdeClient;
use ur_link::rtde::codec::{ClientPackage, ControllerPackage, FrameReader, PROTOCOL_V1, RtdeError};
use ur_link::rtde::types::Value;

fn client(sim: &SimController) -> RtdeClient {
    let addr = SocketAddr::new(IpAddr::V4(Ipv4Addr::LOCALHOST), sim.ports().rtde);
    let mut c = RtdeClient::connect(addr, Duration::from_secs(1), Duration::from_secs(1)).unwrap();
    assert_eq!(c.negotiate().unwrap(), 2);
    c
}

#[test]
fn streams_any_recipe_at_the_requested_frequency() {
    let sim = SimController::start(SimOptions {
        port_offset: 1900,
        ..SimOptions::default()
    })
    .unwrap();
    let mut c = client(&sim);
    let v = c.controller_version().unwrap();
    assert_eq!((v.major, v.minor), (5, 15));
    c.setup_outputs(
        &[
            "timestamp",
            "actual_q",
            "actual_TCP_pose",
            "joint_mode",
            "runtime_state",
            "output_int_register_47",
        ],
        125.0,
    )
    .unwrap();
    c.start().unwrap();
    let (mut first, mut last, mut n) = (None, 0.0, 0);
    let started = Instant::now();
    while started.elapsed() < Duration::from_millis(800) {
        let vals = c.receive().unwrap();
        let t = vals[0].as_f64().unwrap();
        first.get_or_insert(t);
        last = t;
        n += 1;
        assert_eq!(vals[3], Value::Vector6Int32([253; 6]));
        // The TCP pose is the UR5e forward kinematics of the home pose: z is above the base.
        assert!(vals[2].as_vec6().unwrap()[2] > 0.3);
    }
    let span = last - first.unwrap();
    let rate = (n - 1) as f64 / span;
    assert!(
        (rate - 125.0).abs() < 5.0,
        "{n} packages over {span:.3} s of robot time = {rate:.1} Hz"
    );
    // Pause stops the stream; start resumes it.
    c.pause().unwrap();
    c.start().unwrap();
    assert!(c.receive().is_ok());
}

#[test]
fn unknown_names_are_not_found_and_bad_frequencies_refused() {
    let sim = SimController::start(SimOptions {
        port_offset: 1910,
        ..SimOptions::default()
    })
    .unwrap();
    let mut c = client(&sim);
    match c.setup_outputs(&["timestamp", "actual_q_typo"], 500.0) {
        Err(RtdeError::NotFound(names)) => assert_eq!(names, "actual_q_typo"),
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        c.setup_outputs(&["timestamp"], 501.0),
        Err(RtdeError::BadFrequency(_))
    ));
    match c.setup_inputs(&["input_int_register_48"]) {
        Err(RtdeError::NotFound(names)) => assert_eq!(names, "input_int_register_48"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn inputs_in_use_by_another_connection_are_refused_and_freed_on_close() {
    let sim = SimController::start(SimOptions {
        port_offset: 1920,
        ..SimOptions::default()
    })
    .unwrap();
    let mut a = client(&sim);
    // Several recipes on one connection may share a register (ur_rtde does), with ids 1, 2, ….
    assert_eq!(
        a.setup_inputs(&["input_int_register_30", "input_double_register_30"])
            .unwrap(),
        1
    );
    assert_eq!(a.setup_inputs(&["input_int_register_30"]).unwrap(), 2);
    a.setup_outputs(&["timestamp", "input_double_register_30"], 500.0)
        .unwrap();
    a.start().unwrap();
    a.send(1, &[Value::Int32(7), Value::Double(1.25)]).unwrap();
    let seen = (0..50).any(|_| a.receive().unwrap()[1] == Value::Double(1.25));
    assert!(seen, "input register written by the client is read back");
    let mut b = client(&sim);
    match b.setup_inputs(&["input_int_register_30"]) {
        Err(RtdeError::InUse(names)) => assert_eq!(names, "input_int_register_30"),
        other => panic!("{other:?}"),
    }
    drop(a);
    // Released when the owner disconnects.
    let freed = (0..100).any(|_| {
        std::thread::sleep(Duration::from_millis(10));
        b.setup_inputs(&["input_int_register_30"]).is_ok()
    });
    assert!(freed);
}

#[test]
fn protocol_v1_clients_are_served() {
    let sim = SimController::start(SimOptions {
        port_offset: 1930,
        ..SimOptions::default()
    })
    .unwrap();
    let mut s = TcpStream::connect((Ipv4Addr::LOCALHOST, sim.ports().rtde)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
    let mut r = FrameReader::new();
    let mut ask = |s: &mut TcpStream, p: ClientPackage, v: u16| {
        let mut buf = Vec::new();
        p.encode(v, &mut buf).unwrap();
        s.write_all(&buf).unwrap();
        let (t, payload) = r.read_package(s).unwrap();
        ControllerPackage::decode(t, payload, v).unwrap()
    };
    assert_eq!(
        ask(&mut s, ClientPackage::RequestProtocolVersion(3), 2),
        ControllerPackage::ProtocolVersionAccepted(false)
    );
    assert_eq!(
        ask(&mut s, ClientPackage::RequestProtocolVersion(1), 2),
        ControllerPackage::ProtocolVersionAccepted(true)
    );
    match ask(
        &mut s,
        ClientPackage::SetupOutputs {
            frequency: None,
            names: vec!["timestamp".into(), "robot_mode".into()],
        },
        PROTOCOL_V1,
    ) {
        ControllerPackage::SetupOutputsReply {
            recipe_id: None,
            types,
        } => assert_eq!(types, ["DOUBLE", "INT32"]),
        other => panic!("{other:?}"),
    }
    assert_eq!(
        ask(&mut s, ClientPackage::Start, PROTOCOL_V1),
        ControllerPackage::StartAccepted(true)
    );
    let (t, payload) = r.read_package(&mut s).unwrap();
    // v1 data: no recipe id, 8 + 4 bytes.
    assert_eq!((t, payload.len()), (b'U', 12));
}
