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
//! 2. **No torn actions.** A message is `[step_lo, step_hi, a_0 .. a_{D-1}]` as `f32` slots (the
//!    step's two 32-bit halves stored bit for bit with `f32::from_bits`), assembled in the
//!    producer's scratch and pushed with one `push_entire_slice`, i.e. published by a single
//!    release store of the ring's tail. The consumer reads only whole committed messages, copies
//!    them into its table, and answers `take` from that table, which no other thread touches.
//! 3. **Window.** The consumer's *floor* is the last step it asked for. Its table holds steps in
//!    `[floor, floor + capacity)`, at slot `t & mask` of a power-of-two table of at least
//!    `capacity` slots (so distinct steps of one window never share a slot); an entry is present
//!    only if the slot's stored step equals `t`, so stale entries need no clearing. The floor is published through an
//!    `AtomicU64` (relaxed: it guards no other memory). The producer caches the floor it last
//!    read and reloads it only when a step fails the window check against the cache. It refuses
//!    steps at or beyond `floor_seen + capacity`; since `floor_seen <= floor` (the floor only
//!    grows), every message the consumer drains fits its window. Steps below the floor are
//!    dropped on either side.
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
    let (ring_tx, ring_rx) = rtrb::RingBuffer::<f32>::new(msg);
    let floor = Arc::new(AtomicU64::new(0));
    let producer = ActionProducer {
        ring: ring_tx,
        action_dim,
        capacity,
        floor: floor.clone(),
        cached_floor: 0,
        scratch: vec![0.0; msg],
    };
    let consumer = ActionConsumer {
        ring: ring_rx,
        action_dim,
        capacity,
        floor,
        local_floor: 0,
        mask: capacity.next_power_of_two() as u64 - 1,
        steps: vec![EMPTY; capacity.next_power_of_two()],
        actions: vec![0.0; capacity.next_power_of_two() * action_dim],
        scratch: vec![0.0; msg],
    };
    Ok((producer, consumer))
}

/// The writing half: the thread that receives actions from the policy.
#[derive(Debug)]
pub struct ActionProducer {
    ring: rtrb::Producer<f32>,
    action_dim: usize,
    capacity: usize,
    floor: Arc<AtomicU64>,
    /// The consumer's floor as last read (never ahead of the real one).
    cached_floor: u64,
    /// Where messages are assembled before one push (sized for a full ring).
    scratch: Vec<f32>,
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

    /// Puts the action for `step`. Returns `Ok(false)` if the step is known to be behind the
    /// consumer (it is dropped), `Ok(true)` when queued. The producer knows the consumer's floor
    /// as of its last reload (invariant 3), so a step that fell behind since is queued and then
    /// dropped by the consumer instead: either way it is never returned by `take`.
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
        let cap = self.capacity as u64;
        if last >= self.cached_floor.saturating_add(cap) {
            self.cached_floor = self.floor.load(Ordering::Relaxed);
            if last >= self.cached_floor.saturating_add(cap) {
                return Err(Error::StepTooFarAhead { step: last, floor: self.cached_floor, capacity: self.capacity });
            }
        }
        let skip = self.cached_floor.saturating_sub(first_step).min(n as u64) as usize;
        let keep = n - skip;
        if keep == 0 {
            return Ok(0);
        }
        let msg = dim + HEADER;
        // The window check bounds the kept steps to `[floor, floor + capacity)`, so `keep <= capacity`
        // and the messages fit the scratch (sized for `capacity` messages).
        let words = keep * msg;
        for (k, (action, out)) in
            actions.chunks_exact(dim).skip(skip).zip(self.scratch.chunks_exact_mut(msg)).enumerate()
        {
            let step = first_step + (skip + k) as u64;
            out[0] = f32::from_bits(step as u32);
            out[1] = f32::from_bits((step >> 32) as u32);
            out[HEADER..].copy_from_slice(action);
        }
        self.ring
            .push_entire_slice(&self.scratch[..words])
            .map_err(|_| Error::BufferFull { capacity: self.capacity })?;
        Ok(keep)
    }
}

/// The reading half: the fixed-rate control thread.
#[derive(Debug)]
pub struct ActionConsumer {
    ring: rtrb::Consumer<f32>,
    action_dim: usize,
    capacity: usize,
    floor: Arc<AtomicU64>,
    local_floor: u64,
    /// The table has `mask + 1` (a power of two >= capacity) slots; step `t` lives at `t & mask`.
    mask: u64,
    /// Step stored in each slot (`EMPTY` if none).
    steps: Vec<u64>,
    actions: Vec<f32>,
    /// Where drained messages are copied before they are applied (sized for a full ring).
    scratch: Vec<f32>,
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
        let dim = self.action_dim;
        let msg = dim + HEADER;
        let n = self.ring.slots() / msg;
        if n == 0 {
            return;
        }
        let words = n * msg;
        if self.ring.pop_entire_slice(&mut self.scratch[..words]).is_err() {
            return; // unreachable: `slots()` said these words are committed
        }
        for m in self.scratch[..words].chunks_exact(msg) {
            let step = u64::from(m[0].to_bits()) | (u64::from(m[1].to_bits()) << 32);
            // Invariant 3: step < floor + capacity for every message, so the slot is free or stale.
            if step >= self.local_floor && step - self.local_floor < self.capacity as u64 {
                let slot = (step & self.mask) as usize;
                self.steps[slot] = step;
                self.actions[slot * dim..(slot + 1) * dim].copy_from_slice(&m[HEADER..]);
            }
        }
    }

    /// The action for control step `step`, copied into `out` (`[D]`); `Ok(false)` if there is none.
    /// Entries for steps before `step` are dropped. Steps must not go backwards.
    pub fn take(&mut self, step: u64, out: &mut [f32]) -> Result<bool> {
        check_len("take output", out.len(), self.action_dim)?;
        if step < self.local_floor {
            return invalid(format!(
                "take({step}) went backwards: the consumer is already at step {}",
                self.local_floor
            ));
        }
        if step == EMPTY {
            return invalid("step u64::MAX is reserved");
        }
        self.sync(step);
        let slot = (step & self.mask) as usize;
        if self.steps[slot] != step {
            return Ok(false);
        }
        out.copy_from_slice(&self.actions[slot * self.action_dim..(slot + 1) * self.action_dim]);
        Ok(true)
    }

    /// The action held for `step` (at or after the floor), copied into `out`, without moving the
    /// floor: what a client reads to send as the prefix of its next request. `Ok(false)` if
    /// there is none (or `step` is below the floor).
    pub fn peek(&mut self, step: u64, out: &mut [f32]) -> Result<bool> {
        check_len("peek output", out.len(), self.action_dim)?;
        if step == EMPTY {
            return invalid("step u64::MAX is reserved");
        }
        self.sync(self.local_floor);
        let slot = (step & self.mask) as usize;
        if step < self.local_floor || self.steps[slot] != step {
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
    fn peek_reads_without_moving_the_floor() {
        let (mut tx, mut rx) = action_buffer(2, 8).unwrap();
        let mut out = [0.0; 2];
        tx.put_many(3, &[1.0, 1.5, 2.0, 2.5]).unwrap(); // steps 3 and 4
        assert!(rx.peek(4, &mut out).unwrap());
        assert_eq!(out, [2.0, 2.5]);
        assert!(!rx.peek(5, &mut out).unwrap());
        assert_eq!(rx.floor(), 0);
        assert!(rx.take(3, &mut out).unwrap()); // still there for take
        assert_eq!(out, [1.0, 1.5]);
        assert!(!rx.peek(2, &mut out).unwrap()); // below the floor
        assert!(rx.peek(3, &mut out).unwrap(), "the floor step itself is still there");
        assert!(rx.take(4, &mut out).unwrap());
        // step 3 is still in its slot, but below the floor now: gone for peek as for take
        assert!(!rx.peek(3, &mut out).unwrap());
        rx.take(3, &mut out).unwrap_err();
        tx.put(4, &[9.0, 9.5]).unwrap(); // a later write replaces what peek sees
        assert!(rx.peek(4, &mut out).unwrap());
        assert_eq!(out, [9.0, 9.5]);
        assert!(rx.peek(4, &mut [0.0; 3]).is_err());
    }

    #[test]
    fn a_batch_that_starts_below_the_floor_keeps_its_steps_numbered() {
        // 0 < skip < n: the first rows are behind the consumer and skipped, the others keep
        // the step of their row (numbered from first_step + skip, not from first_step)
        let (mut tx, mut rx) = action_buffer(1, 8).unwrap();
        let mut out = [0.0];
        tx.put_many(0, &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]).unwrap();
        // the floor is now 5; then steps 3..=10: step 10 is beyond the producer's cached window,
        // so it reads the floor
        assert!(rx.take(5, &mut out).unwrap());
        let rows = [103.0, 104.0, 105.0, 106.0, 107.0, 108.0, 109.0, 110.0];
        assert_eq!(tx.put_many(3, &rows).unwrap(), 6, "steps 3 and 4 are behind the consumer");
        for step in 5..=10 {
            assert!(rx.take(step, &mut out).unwrap(), "step {step}");
            assert_eq!(out[0], 100.0 + step as f32, "step {step} holds its own row");
        }
    }

    #[test]
    fn sizes_and_floor_are_reported_on_both_sides() {
        let (mut tx, mut rx) = action_buffer(3, 5).unwrap();
        assert_eq!((tx.action_dim(), tx.capacity()), (3, 5));
        assert_eq!((rx.action_dim(), rx.capacity(), rx.floor()), (3, 5, 0));
        // the ring holds one message per step of the window, each D + 2 words
        assert_eq!(tx.free_slots(), 5);
        tx.put_many(0, &[0.0; 6]).unwrap();
        assert_eq!(tx.free_slots(), 3, "two messages wait in the ring");
        let mut out = [0.0; 3];
        assert!(rx.take(1, &mut out).unwrap());
        assert_eq!((rx.floor(), tx.free_slots()), (1, 5), "take drains the ring");
    }

    #[test]
    fn capacity_and_dimension_bounds_are_exact() {
        assert!(matches!(action_buffer(0, 4), Err(Error::InvalidArgument(_))));
        assert!(matches!(action_buffer(1, 0), Err(Error::InvalidArgument(_))));
        assert!(matches!(action_buffer(1, (1 << 24) + 1), Err(Error::InvalidArgument(_))));
        // words = (D + 2) * capacity must stay within 2^30
        assert!(matches!(action_buffer((1 << 28) - 1, 4), Err(Error::InvalidArgument(_))));
        assert!(action_buffer(1, 1).is_ok());
    }

    #[test]
    #[cfg_attr(miri, ignore)] // 16M steps: about 0.7 GB, mostly untouched pages
    fn the_largest_capacity_is_accepted() {
        let (tx, rx) = action_buffer(1, 1 << 24).unwrap();
        assert_eq!((tx.capacity(), rx.capacity()), (1 << 24, 1 << 24));
    }

    #[test]
    fn steps_past_two_to_the_32_keep_their_high_word() {
        // the step travels as two f32 words: low, then high
        let (mut tx, mut rx) = action_buffer(1, 8).unwrap();
        let mut out = [0.0];
        let base = (1u64 << 32) + 7;
        assert!(!rx.take(base, &mut out).unwrap()); // the floor jumps there
        tx.put_many(base, &[1.0, 2.0]).unwrap(); // beyond the cached window: reloads the floor
        assert!(rx.take(base, &mut out).unwrap());
        assert_eq!(out[0], 1.0);
        assert!(rx.take(base + 1, &mut out).unwrap());
        assert_eq!(out[0], 2.0);
    }

    #[test]
    fn the_reserved_last_step_is_refused() {
        let (mut tx, mut rx) = action_buffer(1, 8).unwrap();
        let mut out = [0.0];
        // a batch whose last step would be u64::MAX (the empty marker) overflows
        let err = tx.put_many(u64::MAX - 1, &[1.0, 2.0]).unwrap_err();
        assert!(matches!(err, Error::InvalidArgument(ref m) if m.contains("overflows")), "{err:?}");
        assert!(matches!(tx.put_many(u64::MAX, &[1.0]), Err(Error::InvalidArgument(_))));
        assert!(matches!(rx.take(u64::MAX, &mut out), Err(Error::InvalidArgument(_))));
        assert!(matches!(rx.peek(u64::MAX, &mut out), Err(Error::InvalidArgument(_))));
    }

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
        tx.put(3, &[9.0, 9.0]).unwrap(); // behind the consumer: dropped when drained
        assert_eq!(rx.pending(), 1);
        assert!(tx.put(11, &[1.0, 1.0]).unwrap()); // beyond the cached window: reloads the floor (4)
        assert!(!tx.put(3, &[9.0, 9.0]).unwrap(), "a step known to be stale is refused at once");
        assert_eq!(rx.pending(), 2);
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
        // The producer has not seen the floor move to 5 yet: it queues all 8, the consumer drops 2.
        assert_eq!(tx.put_many(3, &actions).unwrap(), 8);
        assert_eq!(rx.pending(), 6);
        assert!(rx.take(5, &mut out).unwrap());
        assert_eq!(out, [4.0, 5.0]);
        assert!(rx.take(10, &mut out).unwrap());
        assert_eq!(out, [14.0, 15.0]);
        assert!(!rx.take(11, &mut out).unwrap());
    }

    #[test]
    fn two_threads_lose_nothing_and_never_tear() {
        use std::time::{Duration, Instant};
        const N: u64 = 200_000;
        // Both sides retry, but only until this deadline: a lost action fails the test instead of
        // hanging it (the clock is read every 1024 tries, so the interleaving stays fine). Each
        // retry yields its core: on a loaded machine a spinning side would otherwise burn the
        // time slice the other side needs, and the test would take seconds instead of a fraction.
        let deadline = Instant::now() + Duration::from_secs(120);
        let (mut tx, mut rx) = action_buffer(4, 64).unwrap();
        let producer = std::thread::spawn(move || {
            for step in 0..N {
                let a = [step as f32; 4];
                let mut spins = 0u32;
                while let Err(e) = tx.put(step, &a) {
                    assert!(matches!(e, Error::BufferFull { .. } | Error::StepTooFarAhead { .. }));
                    spins = spins.wrapping_add(1);
                    assert!(spins % 1024 != 0 || Instant::now() < deadline, "the buffer stayed full at step {step}");
                    std::thread::yield_now();
                }
            }
        });
        let mut out = [0.0; 4];
        let mut t = 0;
        let mut spins = 0u32;
        while t < N {
            if rx.take(t, &mut out).unwrap() {
                assert!(out.iter().all(|&v| v == t as f32), "torn or wrong action at {t}: {out:?}");
                t += 1;
            } else {
                spins = spins.wrapping_add(1);
                assert!(spins % 1024 != 0 || Instant::now() < deadline, "step {t} never came: an action was lost");
                std::thread::yield_now();
            }
        }
        producer.join().unwrap();
    }
}
