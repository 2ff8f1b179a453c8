//! One physics step of the DLO (60 segments, h = 2 ms) with its held end dragged over the
//! crank board and the other end clamped, the same in free space, and with self-contact on:
//! what the simulated world spends per controller cycle. Reported, never asserted
//! (BENCHMARKS.md).

use criterion::{Criterion, criterion_group, criterion_main};
use dlo_config::Material;
use sim::dlo::{Board, DloParams, FreeSpace, Obstacle, Rod, RodSettings, crank_centreline};

const H: f64 = 0.002;

fn dragged(material: Material, self_contact: bool) -> Rod {
    let p = DloParams::of(material);
    let settings = RodSettings {
        segments: 60,
        self_contact,
        ..RodSettings::default()
    };
    let mut rod = Rod::straight(p, settings, [0.0, 0.0, 0.004], [1.0, 0.0, 0.0]);
    rod.pin(0, Some(rod.nodes()[0]));
    rod.pin(1, Some(rod.nodes()[1]));
    rod
}

fn bench_step(
    c: &mut Criterion,
    name: &str,
    material: Material,
    obstacle: &dyn Obstacle,
    self_contact: bool,
) {
    let mut rod = dragged(material, self_contact);
    let n = rod.nodes().len();
    let mut k = 0u64;
    let drive = |rod: &mut Rod, k: &mut u64| {
        let t = *k as f64 * H;
        rod.pin(
            n - 1,
            Some([0.45 + 0.05 * t.sin(), 0.05 * (0.7 * t).sin(), 0.03]),
        );
        rod.step(H, obstacle);
        *k += 1;
    };
    // Into the dragged, contact-rich state first.
    for _ in 0..2000 {
        drive(&mut rod, &mut k);
    }
    c.bench_function(name, |b| b.iter(|| drive(&mut rod, &mut k)));
}

fn rod_step(c: &mut Criterion) {
    let board = Board::new([0.0; 3], 0.0, crank_centreline());
    for m in Material::ALL {
        bench_step(
            c,
            &format!("rod step 60 seg, {}, crank board", m.name()),
            m,
            &board,
            false,
        );
    }
    bench_step(
        c,
        "rod step 60 seg, cotton, crank board, self-contact",
        Material::Cotton,
        &board,
        true,
    );
    bench_step(
        c,
        "rod step 60 seg, silicone, free space",
        Material::Silicone,
        &FreeSpace,
        false,
    );
}

criterion_group!(benches, rod_step);
criterion_main!(benches);
