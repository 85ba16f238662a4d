//! The command line the diagnostic examples share, `NAME POLICY SCENARIO SEED [SEED...]`: the
//! scenario played by the policy once per seed. POLICY is anything `murmur run --policy`
//! takes (a name or an actor weights file); a bad argument ends the example with one line.

use murmur_policies::Rollout;
use murmur_world::Scenario;

/// Calls `each(seed, steps, rollout)` for every seed on the command line, with a fresh
/// rollout of the scenario built from that seed; `each` steps it `steps` times itself.
pub fn each_seed(name: &str, mut each: impl FnMut(u64, u64, &mut Rollout)) {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        eprintln!("usage: {name} POLICY SCENARIO SEED [SEED...]");
        std::process::exit(2)
    }
    let fail = |e: &dyn std::fmt::Display| -> ! {
        eprintln!("{name}: {e}");
        std::process::exit(1)
    };
    let sc = Scenario::load(&args[1]).unwrap_or_else(|e| fail(&e));
    for seed in &args[2..] {
        let seed: u64 = seed
            .parse()
            .unwrap_or_else(|_| fail(&format!("seed `{seed}`")));
        let mut sc = sc.clone();
        sc.resolve(seed).unwrap_or_else(|e| fail(&e));
        let world = sc.build(seed).unwrap_or_else(|e| fail(&e));
        let mut r = Rollout::new(world, &args[0], seed).unwrap_or_else(|e| fail(&e));
        each(seed, sc.steps, &mut r);
    }
}
