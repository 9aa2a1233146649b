//! The action buffer between the thread that receives streamed actions (producer) and the
//! fixed-rate control thread (consumer).
//!
//! Built on the `rtrb` SPSC ring buffer (wait-free, allocation-free after construction, tested
//! upstream under Miri and loom), plus one atomic that this module adds. It carries whole
//! messages into a step table that the consumer alone owns.
//!
//! # Invariants
//!
//! 1. **Keys.** Each action is keyed by its absolute control step `t` (`u64`, below
//!    `u64::MAX`). A later write for a step replaces an earlier one: messages travel in FIFO
//!    order and the consumer applies them in that order.
//! 2. **No torn actions.** A message is `[step_lo, step_hi, a_0 .. a_{D-1}]` as `u32` words,
//!    written into one `rtrb` write chunk and published by a single `commit_all` (a release
//!    store of the ring's tail). The consumer reads only whole committed messages, copies them
//!    into its table, and answers `take` from that table, which no other thread touches.
//! 3. **Window.** The consumer's *floor* is the last step it asked for. Its table holds steps in
//!    `[floor, floor + capacity)`, at slot `t % capacity`; an entry is present only if the slot's
//!    stored step equals `t`, so stale entries need no clearing. The floor is published through an
//!    `AtomicU64` (relaxed: it guards no other memory). The producer refuses steps at or beyond
//!    `floor_seen + capacity`; since `floor_seen <= floor` (the floor only grows), every message
//!    the consumer drains fits its window. Steps below the floor are dropped on either side.
//! 4. **Never blocks.** `put` returns [`Error::BufferFull`] instead of waiting; `take` drains what
//!    is committed and returns. Neither allocates.
//! 5. **One producer, one consumer.** The halves are separate values (`Send`, not `Sync`), so the
//!    type system forbids two producers; the Python binding enforces it per thread at run time.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crate::error::{check_finite, check_len, invalid, Error, Result};

const EMPTY: u64 = u64::MAX;
const HEADER: usize = 2;

/// Creates a buffer for actions of `action_dim` floats that holds `capacity` steps.
pub fn action_buffer(action_dim: usize, capacity: usize) -> Result<(ActionProducer, ActionConsumer)> {
    if action_dim == 0 {
        return invalid("action_dim must be >= 1");
    }
    if capacity == 0 || capacity > (1 << 24) {
        return invalid(format!("capacity must lie in 1..=16777216, got {capacity}"));
    }
    let msg = action_dim
        .checked_add(HEADER)
        .and_then(|m| m.checked_mul(capacity))
        .filter(|&w| w <= (1 << 30))
        .ok_or_else(|| Error::InvalidArgument("action_dim * capacity is too large".into()))?;
    let (ring_tx, ring_rx) = rtrb::RingBuffer::<u32>::new(msg);
    let floor = Arc::new(AtomicU64::new(0));
    let producer = ActionProducer { ring: ring_tx, action_dim, capacity, floor: floor.clone() };
    let consumer = ActionConsumer {
        ring: ring_rx,
        action_dim,
        capacity,
        floor,
        local_floor: 0,
        steps: vec![EMPTY; capacity],
        actions: vec![0.0; capacity * action_dim],
    };
    Ok((producer, consumer))
}

/// The writing half: the thread that receives actions from the policy.
#[derive(Debug)]
pub struct ActionProducer {
    ring: rtrb::Producer<u32>,
    action_dim: usize,
    capacity: usize,
    floor: Arc<AtomicU64>,
}

impl ActionProducer {
    /// Action dimension `D`.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    /// Steps the consumer's window holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// Messages the ring can take before the consumer drains it.
    pub fn free_slots(&self) -> usize {
        self.ring.slots() / (self.action_dim + HEADER)
    }

    /// Puts the action for `step`. Returns `Ok(false)` if the step is already behind the
    /// consumer (it is dropped, as the consumer would drop it), `Ok(true)` when queued.
    pub fn put(&mut self, step: u64, action: &[f32]) -> Result<bool> {
        check_len("action", action.len(), self.action_dim)?;
        self.put_many(step, action).map(|n| n > 0)
    }

    /// Puts `actions.len() / D` consecutive actions starting at `first_step`, all in one commit:
    /// the consumer sees all of them or none. Steps already behind the consumer are skipped;
    /// returns how many were queued. Validates everything before writing.
    pub fn put_many(&mut self, first_step: u64, actions: &[f32]) -> Result<usize> {
        let dim = self.action_dim;
        if actions.len() % dim != 0 {
            return Err(Error::Shape {
                what: "actions",
                expected: format!("a multiple of D = {dim} elements"),
                got: format!("{}", actions.len()),
            });
        }
        check_finite("action", actions)?;
        let n = actions.len() / dim;
        if n == 0 {
            return Ok(0);
        }
        let last = first_step
            .checked_add(n as u64 - 1)
            .filter(|&s| s < EMPTY)
            .ok_or_else(|| Error::InvalidArgument(format!("step {first_step} + {n} overflows")))?;
        let floor = self.floor.load(Ordering::Relaxed);
        let window_end = floor.saturating_add(self.capacity as u64);
        if last >= window_end {
            return Err(Error::StepTooFarAhead { step: last, floor, capacity: self.capacity });
        }
        let skip = floor.saturating_sub(first_step).min(n as u64) as usize;
        let keep = n - skip;
        if keep == 0 {
            return Ok(0);
        }
        let words = keep * (dim + HEADER);
        let mut chunk = self
            .ring
            .write_chunk(words)
            .map_err(|_| Error::BufferFull { capacity: self.capacity })?;
        let (a, b) = chunk.as_mut_slices();
        let mut out = a.iter_mut().chain(b.iter_mut());
        for (k, action) in actions.chunks_exact(dim).enumerate().skip(skip) {
            let step = first_step + k as u64;
            for w in [step as u32, (step >> 32) as u32].into_iter().chain(action.iter().map(|v| v.to_bits())) {
                // The chunk has exactly `words` slots, so `next` never runs out.
                if let Some(slot) = out.next() {
                    *slot = w;
                }
            }
        }
        chunk.commit_all();
        Ok(keep)
    }
}

/// The reading half: the fixed-rate control thread.
#[derive(Debug)]
pub struct ActionConsumer {
    ring: rtrb::Consumer<u32>,
    action_dim: usize,
    capacity: usize,
    floor: Arc<AtomicU64>,
    local_floor: u64,
    steps: Vec<u64>,
    actions: Vec<f32>,
}

impl ActionConsumer {
    /// Action dimension `D`.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }
    /// Steps the window holds.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
    /// The last step asked for with [`take`](Self::take).
    pub fn floor(&self) -> u64 {
        self.local_floor
    }

    /// Advances the floor to `step` and moves every committed message into the table.
    fn sync(&mut self, step: u64) {
        if step > self.local_floor {
            self.local_floor = step;
            self.floor.store(step, Ordering::Relaxed);
        }
        let msg = self.action_dim + HEADER;
        let n = self.ring.slots() / msg;
        if n == 0 {
            return;
        }
        let Ok(chunk) = self.ring.read_chunk(n * msg) else { return };
        let (a, b) = chunk.as_slices();
        let mut words = a.iter().chain(b.iter()).copied();
        for _ in 0..n {
            let lo = words.next().unwrap_or(0) as u64;
            let hi = words.next().unwrap_or(0) as u64;
            let step = lo | (hi << 32);
            // Invariant 3: step < floor + capacity for every message, so the slot is free or stale.
            if step >= self.local_floor && step - self.local_floor < self.capacity as u64 {
                let slot = (step % self.capacity as u64) as usize;
                self.steps[slot] = step;
                let row = &mut self.actions[slot * self.action_dim..(slot + 1) * self.action_dim];
                for (dst, w) in row.iter_mut().zip(words.by_ref()) {
                    *dst = f32::from_bits(w);
                }
            } else {
                words.by_ref().take(self.action_dim).for_each(drop);
            }
        }
        chunk.commit_all();
    }

    /// The action for control step `step`, copied into `out` (`[D]`); `Ok(false)` if there is none.
    /// Entries for steps before `step` are dropped. Steps must not go backwards.
    pub fn take(&mut self, step: u64, out: &mut [f32]) -> Result<bool> {
        check_len("take output", out.len(), self.action_dim)?;
        if step < self.local_floor {
            return invalid(format!("take({step}) went backwards: the consumer is already at step {}", self.local_floor));
        }
        if step == EMPTY {
            return invalid("step u64::MAX is reserved");
        }
        self.sync(step);
        let slot = (step % self.capacity as u64) as usize;
        if self.steps[slot] != step {
            return Ok(false);
        }
        out.copy_from_slice(&self.actions[slot * self.action_dim..(slot + 1) * self.action_dim]);
        Ok(true)
    }

    /// Drains the ring and counts the actions held for the floor step and later.
    pub fn pending(&mut self) -> usize {
        self.sync(self.local_floor);
        let floor = self.local_floor;
        self.steps.iter().filter(|&&s| s != EMPTY && s >= floor).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn later_write_replaces_and_older_steps_drop() {
        let (mut tx, mut rx) = action_buffer(2, 8).unwrap();
        let mut out = [0.0; 2];
        assert!(tx.put(3, &[1.0, 1.0]).unwrap());
        assert!(tx.put(3, &[2.0, 2.0]).unwrap());
        assert!(tx.put(4, &[4.0, 4.0]).unwrap());
        assert!(!rx.take(2, &mut out).unwrap());
        assert!(rx.take(3, &mut out).unwrap());
        assert_eq!(out, [2.0, 2.0]);
        assert!(rx.take(4, &mut out).unwrap());
        assert!(rx.take(3, &mut out).is_err(), "backwards");
        assert!(!tx.put(3, &[9.0, 9.0]).unwrap(), "stale put is dropped");
        assert_eq!(rx.pending(), 1);
    }

    #[test]
    fn window_and_fullness_are_errors_not_losses() {
        let (mut tx, mut rx) = action_buffer(1, 4).unwrap();
        assert!(matches!(tx.put(4, &[1.0]), Err(Error::StepTooFarAhead { .. })));
        for k in 0..4 {
            tx.put(k, &[k as f32]).unwrap();
        }
        assert!(matches!(tx.put(0, &[5.0]), Err(Error::BufferFull { .. })));
        let mut out = [0.0];
        for k in 0..4 {
            assert!(rx.take(k, &mut out).unwrap());
            assert_eq!(out[0], k as f32);
        }
        assert!(tx.put(6, &[6.0]).unwrap());
        assert!(tx.put(2, &[f32::NAN]).is_err());
        assert!(tx.put(5, &[1.0, 2.0]).is_err());
    }

    #[test]
    fn put_many_is_atomic_and_skips_stale() {
        let (mut tx, mut rx) = action_buffer(2, 16).unwrap();
        let mut out = [0.0; 2];
        rx.take(5, &mut out).unwrap();
        let actions: Vec<f32> = (0..16).map(|k| k as f32).collect();
        assert_eq!(tx.put_many(3, &actions).unwrap(), 6);
        assert!(rx.take(5, &mut out).unwrap());
        assert_eq!(out, [4.0, 5.0]);
        assert!(rx.take(10, &mut out).unwrap());
        assert_eq!(out, [14.0, 15.0]);
        assert!(!rx.take(11, &mut out).unwrap());
    }

    #[test]
    fn two_threads_lose_nothing_and_never_tear() {
        const N: u64 = 200_000;
        let (mut tx, mut rx) = action_buffer(4, 64).unwrap();
        let producer = std::thread::spawn(move || {
            for step in 0..N {
                let a = [step as f32; 4];
                while let Err(e) = tx.put(step, &a) {
                    assert!(matches!(e, Error::BufferFull { .. } | Error::StepTooFarAhead { .. }));
                    std::hint::spin_loop();
                }
            }
        });
        let mut out = [0.0; 4];
        let mut t = 0;
        while t < N {
            if rx.take(t, &mut out).unwrap() {
                assert!(out.iter().all(|&v| v == t as f32), "torn or wrong action at {t}: {out:?}");
                t += 1;
            }
        }
        producer.join().unwrap();
    }
}
