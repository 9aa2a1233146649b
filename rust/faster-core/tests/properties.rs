//! Property tests of the schedule, the sampling bookkeeping and the action buffer.

use std::collections::BTreeMap;

use faster_core::{action_buffer, DeadlineTiming, SamplingPlan, SamplingRun, Schedule, ScheduleKind};
use proptest::prelude::*;

/// (H, N, alpha, u0 or default, d); N = 1 with the default u0 = (N-1)/N = 0 included.
fn has_config() -> impl Strategy<Value = (usize, usize, f64, Option<f64>, usize)> {
    (1usize..64, 1usize..24, 0.05f64..2.0, prop::option::of(0.01f64..0.99))
        .prop_flat_map(|(h, n, a, u0)| (Just(h), Just(n), Just(a), Just(u0), 0..h))
}

fn grid(n: usize) -> impl Iterator<Item = f64> {
    (0..=4 * n).map(move |k| k as f64 / (4 * n) as f64)
}

/// (H, N, alpha, d, s, timing): a deadline schedule's inputs, with timings from no slack to a lot.
fn deadline_config() -> impl Strategy<Value = (usize, usize, f64, usize, usize, DeadlineTiming)> {
    (2usize..48, 1usize..16, 0.1f64..2.0).prop_flat_map(|(h, n, a)| {
        (Just(h), Just(n), Just(a), 0..h - 1).prop_flat_map(|(h, n, a, d)| {
            let timing = (0.01f64..0.1, 0.0f64..0.5, 0.0f64..0.05, 0.0f64..0.02);
            (Just(h), Just(n), Just(a), Just(d), 1..=h - d, timing).prop_map(|(h, n, a, d, s, (dt, vlm, ae, m))| {
                (h, n, a, d, s, DeadlineTiming { dt_ctrl: dt, t_vlm: vlm, t_ae: ae, margin: m, execution_horizon: s })
            })
        })
    })
}

proptest! {
    #[test]
    fn deadline_never_fewer_steps_than_has_monotone_and_on_time((h, n, alpha, d, s, t) in deadline_config()) {
        let dl = Schedule::deadline(h, n, alpha, None, t).unwrap();
        let has = Schedule::horizon_aware(h, n, alpha, None).unwrap();
        let (k, k_has) = (dl.finalize_steps(d).unwrap(), has.finalize_steps(d).unwrap());
        prop_assert_eq!(&k[..d], &k_has[..d]);
        prop_assert!(k[d..].iter().zip(&k_has[d..]).all(|(a, b)| a >= b && *a <= n), "never fewer: {:?} {:?}", k, k_has);
        prop_assert!(k[d..].windows(2).all(|w| w[0] <= w[1]), "monotone: {:?}", k);
        let u = dl.hit_times(d).unwrap();
        prop_assert!(u[d..].windows(2).all(|w| w[0] >= w[1]), "hit times fall: {:?}", u);
        for i in d..d + s {
            // every step beyond HAS's ends by the index's due tick and by the next request
            let done = t.t_vlm + k[i] as f64 * t.t_ae + t.margin;
            let due = i.min(s) as f64 * t.dt_ctrl;
            prop_assert!(k[i] == k_has[i] || done <= due + 1e-9, "index {} final at {} > {}", i, done, due);
            // and no step more would have
            if k[i] < n {
                let more = t.t_vlm + (k[i] + 1) as f64 * t.t_ae + t.margin;
                prop_assert!(more > due - 1e-9 || t.t_ae == 0.0, "index {} could take step {}", i, k[i] + 1);
            }
        }
        // the table and the finalize steps agree, as for HAS
        let table = dl.timestep_table(d).unwrap();
        for i in d..h {
            prop_assert_eq!(table[k[i] * h + i], 0.0);
            prop_assert!(table[(k[i] - 1) * h + i] > 0.0);
        }
        prop_assert_eq!(dl.steps_to_finalize(d, s).unwrap(), k[d..d + s].iter().copied().max().unwrap());
    }

    #[test]
    fn deadline_is_has_without_slack_and_constant_with_unlimited((h, n, alpha, d, s, t) in deadline_config()) {
        let none = DeadlineTiming { t_vlm: 1e6, ..t };
        let dl = Schedule::deadline(h, n, alpha, None, none).unwrap();
        let has = Schedule::horizon_aware(h, n, alpha, None).unwrap();
        prop_assert_eq!(dl.timestep_table(d).unwrap(), has.timestep_table(d).unwrap());
        let unlimited = DeadlineTiming { dt_ctrl: 1e6, t_vlm: 0.0, margin: 0.0, execution_horizon: s, ..t };
        let dl = Schedule::deadline(h, n, alpha, None, unlimited).unwrap();
        let constant = Schedule::constant(h, n).unwrap();
        let d = d.max(1); // index 0 is due at the observation's own tick
        if d < h {
            prop_assert_eq!(dl.timestep_table(d).unwrap(), constant.timestep_table(d).unwrap());
        }
    }

    #[test]
    fn tau_in_unit_interval_and_monotone((h, n, alpha, u0, d) in has_config()) {
        let s = Schedule::horizon_aware(h, n, alpha, u0).unwrap();
        let mut prev: Option<Vec<f32>> = None;
        for rho in grid(n) {
            let tau = s.local_timesteps(rho, d).unwrap();
            prop_assert!(tau.iter().all(|t| (0.0..=1.0).contains(t)));
            prop_assert!(tau[..d].iter().all(|&t| t == 0.0));
            // Later actions are never cleaner than earlier ones (hit times fall with the index).
            prop_assert!(tau[d..].windows(2).all(|w| w[0] <= w[1]), "index monotone {:?}", tau);
            if let Some(p) = &prev {
                prop_assert!(p.iter().zip(&tau).all(|(a, b)| a <= b), "rho monotone");
            }
            prev = Some(tau);
        }
    }

    #[test]
    fn finalize_steps_match_the_table((h, n, alpha, u0, d) in has_config()) {
        let s = Schedule::horizon_aware(h, n, alpha, u0).unwrap();
        let table = s.timestep_table(d).unwrap();
        let f = s.finalize_steps(d).unwrap();
        for i in 0..h {
            let expected = if i < d { 0 } else { (1..=n).find(|&j| table[j * h + i] == 0.0).unwrap() };
            prop_assert_eq!(f[i], expected);
            if i >= d {
                // Not final one step earlier: tau^{f} > 0.
                prop_assert!(table[(f[i] - 1) * h + i] > 0.0);
            }
        }
        prop_assert!(f[d..].windows(2).all(|w| w[0] <= w[1]));
        for sh in 1..=h - d {
            let expect = f[d..d + sh].iter().copied().max().unwrap();
            prop_assert_eq!(s.steps_to_finalize(d, sh).unwrap(), expect);
        }
    }

    #[test]
    fn default_u0_finalizes_first_action_after_one_step(h in 1usize..80, n in 1usize..40, alpha in 0.05f64..2.0, dfrac in 0.0f64..1.0) {
        let d = ((h as f64 * dfrac) as usize).min(h - 1);
        let s = Schedule::horizon_aware(h, n, alpha, None).unwrap();
        let f = s.finalize_steps(d).unwrap();
        prop_assert_eq!(f[d], 1);
        if d < h - 1 {
            prop_assert_eq!(f[h - 1], n);
            for rho in grid(n) {
                prop_assert_eq!(s.local_timesteps(rho, d).unwrap()[h - 1], rho as f32, "index H-1 follows the constant schedule");
            }
        }
    }

    /// N = 1 (a one-step flow policy): the default u0 = (N-1)/N = 0 makes every hit time 0, so
    /// each action's local timestep goes from 1 to 0 (final) in the single step, every action
    /// is dispatched after step 1, and Euler is exact on a straight field in that one step.
    #[test]
    fn one_step_default_finalizes_every_action(h in 1usize..80, alpha in 0.05f64..2.0, dfrac in 0.0f64..1.0, dim in 1usize..6) {
        let d = ((h as f64 * dfrac) as usize).min(h - 1);
        let s = Schedule::horizon_aware(h, 1, alpha, None).unwrap();
        let u = s.hit_times(d).unwrap();
        prop_assert!(u[..d].iter().all(|&x| x == 1.0));
        prop_assert!(u[d..].iter().all(|&x| x == 0.0), "hit times {:?}", u);
        let t = s.timestep_table(d).unwrap();
        prop_assert!(t[..h].iter().enumerate().all(|(i, &x)| x == if i < d { 0.0 } else { 1.0 }), "tau^1 is pure noise");
        prop_assert!(t[h..].iter().all(|&x| x == 0.0), "tau^2 = 0: every action final after step 1");
        let f = s.finalize_steps(d).unwrap();
        prop_assert!(f[..d].iter().all(|&x| x == 0) && f[d..].iter().all(|&x| x == 1), "hit steps {:?}", f);
        for sh in 1..=h - d {
            prop_assert_eq!(s.steps_to_finalize(d, sh).unwrap(), 1);
        }
        let target: Vec<f32> = (0..h * dim).map(|k| (k % 7) as f32 * 0.25 - 0.5).collect();
        let eps: Vec<f32> = (0..h * dim).map(|k| ((k * 5) % 9) as f32 * 0.2 - 0.8).collect();
        let v: Vec<f32> = eps.iter().zip(&target).map(|(e, a)| e - a).collect();
        let mut x = eps.clone();
        faster_core::apply_prefix(&mut x, &target[..d * dim], h, dim).unwrap();
        let mut run = SamplingRun::new(SamplingPlan::new(&s, d, Some(h - d)).unwrap());
        prop_assert_eq!(run.plan().num_steps(), 1);
        let new = run.step(&mut x, &v, dim, Some(&target[..d * dim])).unwrap().to_vec();
        prop_assert_eq!(new, (d..h).collect::<Vec<_>>());
        prop_assert!(run.is_done());
        for (a, b) in x.iter().zip(&target) {
            prop_assert!((a - b).abs() < 1e-6);
        }
    }

    /// The one-step schedule is the limit u0 -> 0 of eq. supp2 at N = 1: for any u0 in (0, 1) the
    /// table and the hit steps are already those of u0 = 0 (rho takes only the values 1 and 0),
    /// and the hit times u_i = (1 - x_i^alpha) * u0 tend to 0 linearly in u0.
    #[test]
    fn one_step_default_is_the_limit_of_the_general_formula(h in 1usize..64, alpha in 0.05f64..2.0, dfrac in 0.0f64..1.0, u0 in 1e-9f64..0.999) {
        let d = ((h as f64 * dfrac) as usize).min(h - 1);
        let limit = Schedule::horizon_aware(h, 1, alpha, None).unwrap();
        let s = Schedule::horizon_aware(h, 1, alpha, Some(u0)).unwrap();
        prop_assert_eq!(s.timestep_table(d).unwrap(), limit.timestep_table(d).unwrap());
        prop_assert_eq!(s.finalize_steps(d).unwrap(), limit.finalize_steps(d).unwrap());
        let (u, u_lim) = (s.hit_times(d).unwrap(), limit.hit_times(d).unwrap());
        for i in d..h {
            prop_assert!(u[i] >= 0.0 && u[i] <= u0 && u[i] - u_lim[i] <= u0, "u_{} = {} for u0 = {}", i, u[i], u0);
        }
        prop_assert_eq!(u[d], u0);
        // And the default is that limit, u0 = (N - 1) / N = 0, stored as such.
        prop_assert_eq!(limit.kind(), ScheduleKind::HorizonAware { alpha, u0: 0.0 });
    }

    #[test]
    fn constant_schedule_finalizes_at_step_n(h in 1usize..80, n in 1usize..40, dfrac in 0.0f64..1.0) {
        let d = ((h as f64 * dfrac) as usize).min(h - 1);
        let s = Schedule::constant(h, n).unwrap();
        let f = s.finalize_steps(d).unwrap();
        prop_assert!(f[d..].iter().all(|&x| x == n));
        prop_assert_eq!(s.steps_to_finalize(d, h - d).unwrap(), n);
        prop_assert_eq!(s.steps_to_finalize(d, 1).unwrap(), n);
    }

    #[test]
    fn a_run_dispatches_each_valid_index_once((h, n, alpha, u0, d) in has_config(), sfrac in 0.0f64..1.0) {
        let s = Schedule::horizon_aware(h, n, alpha, u0).unwrap();
        let sh = 1 + ((h - d - 1) as f64 * sfrac) as usize;
        let plan = SamplingPlan::new(&s, d, Some(sh)).unwrap();
        let f = plan.finalize_steps().to_vec();
        let steps = plan.num_steps();
        let mut run = SamplingRun::new(plan);
        let mut seen = Vec::new();
        while !run.is_done() {
            let j = run.next_step();
            for &i in run.advance().unwrap() {
                prop_assert_eq!(f[i], j);
                seen.push(i);
            }
        }
        prop_assert_eq!(run.next_step() - 1, steps);
        let expected: Vec<usize> = (d..h).filter(|&i| f[i] <= steps).collect();
        prop_assert_eq!(&seen, &expected);
        prop_assert!((d..d + sh).all(|i| seen.contains(&i)), "execution horizon not final");
    }

    #[test]
    fn euler_is_exact_on_a_straight_field((h, n, alpha, u0, d) in has_config(), dim in 1usize..9, seed in any::<u64>()) {
        let s = Schedule::horizon_aware(h, n, alpha, u0).unwrap();
        let mut rng = seed;
        let mut next = || { rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); ((rng >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0 };
        let target: Vec<f32> = (0..h * dim).map(|_| next()).collect();
        let eps: Vec<f32> = (0..h * dim).map(|_| next()).collect();
        let v: Vec<f32> = eps.iter().zip(&target).map(|(e, a)| e - a).collect();
        let prefix = &target[..d * dim];
        let mut x = eps.clone();
        faster_core::apply_prefix(&mut x, prefix, h, dim).unwrap();
        let mut run = SamplingRun::new(SamplingPlan::new(&s, d, None).unwrap());
        while !run.is_done() {
            run.step(&mut x, &v, dim, Some(prefix)).unwrap();
        }
        for (a, b) in x.iter().zip(&target) {
            prop_assert!((a - b).abs() < 1e-5);
        }
    }

    #[test]
    fn training_rows_match_inference_timesteps(
        (h, n, alpha, u0, _d) in has_config(),
        rows in prop::collection::vec((0.0f64..=1.0, 0.0f64..1.0, any::<bool>()), 1..16),
    ) {
        let s = Schedule::horizon_aware(h, n, alpha, u0).unwrap();
        let rho: Vec<f64> = rows.iter().map(|r| r.0).collect();
        let delay: Vec<usize> = rows.iter().map(|r| ((r.1 * h as f64) as usize).min(h - 1)).collect();
        let flags: Vec<bool> = rows.iter().map(|r| r.2).collect();
        let mut tau = vec![0.0; rows.len() * h];
        let mut mask = vec![false; rows.len() * h];
        s.training_timesteps_into(&rho, &delay, &flags, &mut tau, &mut mask).unwrap();
        let c = Schedule::constant(h, n).unwrap();
        for b in 0..rows.len() {
            let expected = if flags[b] { s.local_timesteps(rho[b], delay[b]) } else { c.local_timesteps(rho[b], delay[b]) }.unwrap();
            prop_assert_eq!(&tau[b * h..(b + 1) * h], expected.as_slice());
            for i in 0..h {
                prop_assert_eq!(mask[b * h + i], i >= delay[b]);
            }
        }
    }

    /// The buffer against a model: a map from step to the latest action, windowed by the floor.
    #[test]
    fn buffer_matches_a_model(ops in prop::collection::vec((any::<bool>(), 0u64..40, 0u8..4), 1..300)) {
        let cap = 8;
        let (mut tx, mut rx) = action_buffer(3, cap).unwrap();
        let mut model: BTreeMap<u64, f32> = BTreeMap::new();
        let mut floor = 0u64;
        let mut queued = 0usize;
        let mut out = [0.0f32; 3];
        for (k, (is_put, step, adv)) in ops.into_iter().enumerate() {
            if is_put {
                let val = k as f32;
                match tx.put(step, &[val; 3]) {
                    Ok(true) => { model.insert(step, val); queued += 1; }
                    Ok(false) => prop_assert!(step < floor),
                    Err(faster_core::Error::StepTooFarAhead { .. }) => prop_assert!(step >= floor + cap as u64),
                    Err(faster_core::Error::BufferFull { .. }) => prop_assert_eq!(queued, cap),
                    Err(e) => prop_assert!(false, "unexpected {e}"),
                }
            } else {
                floor += adv as u64;
                let got = rx.take(floor, &mut out).unwrap();
                queued = 0;
                model.retain(|&s, _| s >= floor);
                match model.get(&floor) {
                    Some(&v) => { prop_assert!(got); prop_assert_eq!(out, [v; 3]); }
                    None => prop_assert!(!got),
                }
                prop_assert_eq!(rx.pending(), model.len());
            }
        }
    }
}
