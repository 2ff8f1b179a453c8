//! The scripted expert through the servo in lock-step: the machinery (chunks made, accepted,
//! limited, the world judged), not the expert's success rate (a result, reported by
//! `dlo-servo expert`).

use dlo_config::{Config, Material, Profile, Task};
use sim::expert_episode::{EpisodeSpec, run_episode};

#[test]
fn an_episode_runs_through_the_servo_to_a_verdict() {
    let config = Config::builtin(Profile::Sim);
    for (task, material) in [
        (Task::SH, Material::ThinAcrylic),
        (Task::C, Material::Cotton),
    ] {
        let spec = EpisodeSpec {
            task,
            material,
            tuned_for: material,
            seed: 0,
            time_limit: 60.0,
            lead_time: sim::expert_episode::LEAD_TIME,
            record: material == Material::Cotton,
            vary: if material == Material::Cotton {
                0.2
            } else {
                0.0
            },
        };
        let out = run_episode(&config, &spec).expect("the episode starts");
        eprintln!("{task:?} {material:?}: {out:?}");
        assert!(out.finished, "{out:?}");
        assert!(out.verdict.is_some(), "{out:?}");
        assert_eq!(out.fault, None);
        assert_eq!(out.chunks_refused, 0, "{out:?}");
        assert_eq!(out.unreachable, 0, "{out:?}");
        // Faster than real time with the servo in the loop (the figure is a benchmark's; this
        // only says the harness does not wait on a clock).
        assert!(out.wall_time.as_secs_f64() < out.sim_time, "{out:?}");
        assert!(out.chunks_sent as f64 > 0.9 * out.sim_time / 0.1, "{out:?}");
        assert!(!out.over_tension, "{out:?}");
        match &out.record {
            Some(r) => {
                // Every tick's telemetry, and the DLO every 100 ms.
                let ticks = (out.sim_time / 0.002).round() as usize;
                assert!(
                    r.telemetry.len() + 2 >= ticks,
                    "{} of {ticks}",
                    r.telemetry.len()
                );
                assert!(r.dlo.len() + 1 >= ticks / 50);
                assert!(r.world.verdict().is_some());
            }
            None => assert_ne!(material, Material::Cotton),
        }
    }
}

/// A configuration's `[world]` options reach the world the lock-step harness and the simulated
/// controller place (off as the built-in profile has them).
#[test]
fn the_configurations_world_physics_reach_the_placed_world() {
    let mut config = Config::builtin(Profile::Sim);
    let params = sim::dlo::DloParams::of(Material::Cotton);
    let settings = |c: &Config| {
        let (ls, _) =
            sim::lockstep::Lockstep::at_episode_start(c, Task::C, Material::Cotton, params, 0)
                .expect("the start is reachable");
        *ls.controller
            .world
            .as_ref()
            .expect("a world")
            .rod()
            .settings()
    };
    let off = settings(&config);
    assert!(!off.plastic_set && !off.self_contact);
    config.world.plastic_set = true;
    let on = settings(&config);
    assert!(on.plastic_set && !on.self_contact);
    config.world = dlo_config::WorldConfig {
        self_contact: true,
        plastic_set: false,
    };
    let on = settings(&config);
    assert!(!on.plastic_set && on.self_contact);

    let physics = dlo_config::WorldConfig {
        self_contact: true,
        plastic_set: true,
    };
    let sim = sim::SimController::start(sim::SimOptions {
        port_offset: 2350,
        world: Some(sim::WorldSpec {
            task: Task::SV,
            material: Material::Cotton,
            seed: 0,
            tool_offset: config.servo.workspace.tool_offset,
            vary: 0.0,
            physics,
        }),
        ..sim::SimOptions::default()
    })
    .expect("the simulated UR5e starts");
    let placed = sim.with_state(|s| *s.world.as_ref().expect("a world").rod().settings());
    assert!(placed.plastic_set && placed.self_contact);
}
