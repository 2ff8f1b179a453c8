//! The dashboard and gripper clients against the simulator's servers.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::time::Duration;

use sim::{SimController, SimFault, SimOptions};
use ur_link::dashboard::{DashboardClient, DashboardError};
use ur_link::gripper::GripperClient;

const LOCAL: IpAddr = IpAddr::V4(Ipv4Addr::LOCALHOST);

#[test]
fn dashboard_commands_and_protective_stop_unlock_rule() {
    let sim = SimController::start(SimOptions {
        port_offset: 1500,
        ..SimOptions::default()
    })
    .unwrap();
    let mut d = DashboardClient::connect(
        SocketAddr::new(LOCAL, sim.ports().dashboard),
        Duration::from_secs(1),
    )
    .unwrap();
    assert_eq!(d.robot_mode().unwrap(), "RUNNING");
    assert_eq!(d.safety_status().unwrap(), "NORMAL");
    assert!(d.is_in_remote_control().unwrap());
    d.power_on().unwrap();
    d.brake_release().unwrap();
    d.stop().unwrap();
    sim.inject(SimFault::ProtectiveStop);
    assert_eq!(d.safety_status().unwrap(), "PROTECTIVE_STOP");
    // Within 5 s the controller refuses, naming the rule.
    match d.unlock_protective_stop() {
        Err(DashboardError::Refused { reply, .. }) => assert!(reply.contains("5s"), "{reply}"),
        other => panic!("{other:?}"),
    }
    // The simulator's own clock decides: advance it past 5 s.
    sim.with_state(|s| {
        for _ in 0..2600 {
            s.advance();
        }
    });
    d.unlock_protective_stop().unwrap();
    assert_eq!(d.safety_status().unwrap(), "NORMAL");
    assert!(
        d.command("bogus")
            .unwrap()
            .starts_with("could not understand")
    );
    sim.inject(SimFault::EmergencyStop(true));
    assert_eq!(d.robot_mode().unwrap(), "POWER_OFF");
    assert!(
        d.power_on().is_err(),
        "no power while the e-stop is pressed"
    );
}

#[test]
fn gripper_activates_moves_and_reports_position() {
    let sim = SimController::start(SimOptions {
        port_offset: 1600,
        ..SimOptions::default()
    })
    .unwrap();
    let mut g = GripperClient::connect(
        SocketAddr::new(LOCAL, sim.ports().gripper),
        Duration::from_secs(1),
    )
    .unwrap();
    g.activate(Duration::from_secs(1)).unwrap();
    g.go_to(180, 255, 100).unwrap();
    std::thread::sleep(Duration::from_millis(900));
    assert_eq!(g.position().unwrap(), 180);
}
