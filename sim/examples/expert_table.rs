//! Runs the scripted expert kinematically (the TCP exactly where it is commanded) on every cell
//! and prints success per cell and the cross-material table; a tuning aid, not the servo loop.
//! `cargo run -p sim --release --example expert_table -- [seeds] [task]`
//!
//! Overrides from the environment: the DLO's parameters as factors (`EI`, `MU` for both friction
//! coefficients, `RHO`) or values (`DIA` m, `DAMP` ratio, `EA` N); the expert's settings (`LEAD`,
//! `TAUT`, `TURN`, `NUDGE`, `HGAIN`, `SPEED`, `FOLLOW`, `TILT` degrees, `KP`, `KI`) and its
//! look-ahead (`LOOKN` candidates each side, `LOOKH` horizon s, `LOOKEVERY` s, `LOOKSP` m);
//! `MAT` one row, `DIAG` the diagonal only, `VERBOSE`, `NODES`, `TRACE=FILE`, `PLAN`, `DELAY`.

use dlo_config::{Material, Task};
use sim::dlo::world::EpisodeStart;
use sim::dlo::{Expert, ExpertSettings, World};

fn episode(task: Task, material: Material, tuned: Material, seed: u64, verbose: bool) -> bool {
    let tool = [0.0, 0.0, 0.15];
    let home = rt_core::robot::virtual_ur5e::VirtualUr5e::home();
    let s = EpisodeStart::find(task, material, seed, tool, home).expect("reachable");
    let mut params = sim::dlo::DloParams::of(material);
    if let Some(k) = std::env::var("EI").ok().and_then(|v| v.parse::<f64>().ok()) {
        params.bending_stiffness *= k;
    }
    if let Some(k) = std::env::var("MU").ok().and_then(|v| v.parse::<f64>().ok()) {
        params.friction_static *= k;
        params.friction_kinetic *= k;
    }
    if let Some(k) = std::env::var("DIA")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        params.diameter = k;
    }
    if let Some(k) = std::env::var("DAMP")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        params.damping_ratio = k;
    }
    if let Some(k) = std::env::var("EA").ok().and_then(|v| v.parse::<f64>().ok()) {
        params.stretch_stiffness = k;
    }
    if let Some(k) = std::env::var("RHO")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        params.linear_density *= k;
    }
    let mut world = World::with_params(task, material, params, seed, s.tcp, s.tool_z);
    let mut settings = ExpertSettings::for_material(tuned);
    // Tuning overrides from the environment (the module's documentation lists them).
    let var = |name: &str| std::env::var(name).ok().and_then(|v| v.parse::<f64>().ok());
    settings.lead = var("LEAD").unwrap_or(settings.lead);
    settings.tautness = var("TAUT").unwrap_or(settings.tautness);
    settings.turn_ahead = var("TURN").unwrap_or(settings.turn_ahead);
    settings.anchor_nudge = var("NUDGE").unwrap_or(settings.anchor_nudge);
    settings.height_gain = var("HGAIN").unwrap_or(settings.height_gain);
    settings.lay_speed = var("SPEED").unwrap_or(settings.lay_speed);
    settings.groove_follow = var("FOLLOW").unwrap_or(settings.groove_follow);
    settings.tilt = var("TILT").map_or(settings.tilt, f64::to_radians);
    settings.steer_gain = var("KP").unwrap_or(settings.steer_gain);
    settings.steer_integral = var("KI").unwrap_or(settings.steer_integral);
    settings.look_ahead.each_side =
        var("LOOKN").map_or(settings.look_ahead.each_side, |v| v as usize);
    settings.look_ahead.horizon = var("LOOKH").unwrap_or(settings.look_ahead.horizon);
    settings.look_ahead.every = var("LOOKEVERY").unwrap_or(settings.look_ahead.every);
    settings.look_ahead.spacing = var("LOOKSP").unwrap_or(settings.look_ahead.spacing);
    let mut expert = Expert::new(settings, &world, s.tcp);
    let mut last_phase = String::new();
    let delay = std::env::var("DELAY")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .unwrap_or(0);
    let mut queue = std::collections::VecDeque::new();
    let chunked = std::env::var("PLAN").is_ok();
    let mut plan: Vec<sim::dlo::ExpertCommand> = Vec::new();
    let mut plan_at = 0usize;
    for k in 0..30_000 {
        if chunked && k % 50 == 0 {
            let mut p = vec![expert.plan(&world, 0, 1, 1)[0]];
            p.extend(expert.plan(&world, 0, 16, 16));
            plan = p;
            plan_at = k;
        }
        expert.look_ahead(&world);
        let mut c = expert.step(&world);
        if chunked {
            // Where the plan made at `plan_at` puts the TCP now (linear between its actions).
            let j = (k - plan_at) as f64 / 16.0;
            let (i, f) = (j.floor() as usize, j.fract());
            let (a, b) = (plan[i.min(16)], plan[(i + 1).min(16)]);
            c.tcp = std::array::from_fn(|d| a.tcp[d] + f * (b.tcp[d] - a.tcp[d]));
            c.closed = a.closed;
        }
        queue.push_back(c);
        let applied = if queue.len() > delay {
            queue.pop_front().unwrap()
        } else {
            *queue.front().unwrap()
        };
        world.step(applied.tcp, applied.tool_z, applied.closed);
        if verbose {
            let ph = format!("{:?}", expert.phase());
            let name = ph.split('(').next().unwrap().to_string();
            let every = std::env::var("EVERY")
                .ok()
                .and_then(|v| v.parse().ok())
                .unwrap_or(500);
            if name != last_phase || k % every == 0 {
                let b = world.board().to_board(c.tcp);
                println!(
                    "  t={:.2} {ph} tcp=({:.3},{:.3},{:.3}) td={:.3} strain={:.4}",
                    world.time(),
                    b[0],
                    b[1],
                    b[2],
                    Expert::touchdown(&world).along_dlo,
                    world.rod().report().max_elongation
                );
                if std::env::var("RR").is_ok() {
                    println!("     {:?}", world.rod().report());
                }
                last_phase = name;
            }
        }
        if let Ok(path) = std::env::var("TRACE")
            && k % 250 == 0
        {
            use std::io::Write;
            let mut f = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(path)
                .unwrap();
            for p in world.rod().nodes() {
                let b = world.board().to_board(*p);
                writeln!(f, "{:.3},{:.5},{:.5},{:.5}", world.time(), b[0], b[1], b[2]).unwrap();
            }
            let b = world.board().to_board(c.tcp);
            writeln!(
                f,
                "{:.3},{:.5},{:.5},{:.5},tcp",
                world.time(),
                b[0],
                b[1],
                b[2]
            )
            .unwrap();
        }
        if std::env::var("SNAP")
            .ok()
            .and_then(|v| v.parse::<usize>().ok())
            == Some(k)
        {
            for (i, p) in world.rod().nodes().iter().enumerate().take(20) {
                let b = world.board().to_board(*p);
                println!("   snap node {i:2} ({:.4},{:.4},{:.4})", b[0], b[1], b[2]);
            }
        }
        if expert.done() && world.verdict().is_some() {
            break;
        }
    }
    if std::env::var("NODES").is_ok() {
        for (i, p) in world.rod().nodes().iter().enumerate().step_by(3) {
            let b = world.board().to_board(*p);
            let c = world.board().centreline.closest_exhaustive([b[0], b[1]]);
            println!(
                "   node {i:2} ({:.3},{:.3},{:.4}) d={:.4} s={:.3}",
                b[0], b[1], b[2], c.distance, c.arclength
            );
        }
    }
    match world.verdict() {
        Some(v) => {
            if verbose {
                println!("  {v} first outside {:?}", v.first_outside);
            }
            v.success
        }
        None => false,
    }
}

fn main() {
    let seeds: u64 = std::env::args().nth(1).map_or(5, |s| s.parse().unwrap());
    let only: Option<String> = std::env::args().nth(2);
    let verbose = std::env::var("VERBOSE").is_ok();
    for task in Task::ALL {
        if only.as_ref().is_some_and(|o| o != task.name()) {
            continue;
        }
        println!(
            "task {} (rows: tuned for, columns: material held)",
            task.name()
        );
        for tuned in Material::ALL {
            if std::env::var("MAT").is_ok_and(|m| m != tuned.name()) {
                continue;
            }
            let mut row = format!("{:>14}", tuned.name());
            for m in Material::ALL {
                if std::env::var("DIAG").is_ok() && m != tuned {
                    row += "      -";
                    continue;
                }
                let ok = (0..seeds)
                    .filter(|&seed| episode(task, m, tuned, seed, verbose))
                    .count();
                row += &format!(" {:>5.0}%", 100.0 * ok as f64 / seeds as f64);
            }
            println!("{row}");
        }
    }
}
