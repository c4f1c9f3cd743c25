//! Replay shards (docs/METHOD.md §2): one per actor, a ring of the newest `capacity` transitions
//! per env. The next observation of a transition is the next record of the same env's ring,
//! so a transition can be sampled for TD once its successor has arrived, or when it is
//! terminal (no bootstrap). A time-out is terminal for the episode but not for TD
//! (TRUNCATED): the actor sends the observation it ended in as a FINAL record right after
//! it, which is its successor; FINAL records are never sampled themselves.

use std::collections::VecDeque;

use rand::Rng;
use xnavdp_shm_protocol::{Transition, first_sequence, flags, incarnation_of};

/// One actor's replay.
pub struct Shard {
    rings: Vec<VecDeque<Box<Transition>>>,
    capacity: usize,
    /// Highest sequence number seen, for the dropped count.
    last_sequence: Option<u64>,
    pub received: u64,
    /// Sequence numbers skipped: sent by the actor but never received. A restarted actor
    /// starts a new range; only the gaps within each incarnation's count.
    pub dropped: u64,
}

/// A sampled transition, the rewards of its m-step return and, unless the episode ended
/// in a true terminal within those m steps, the record it bootstraps from.
pub struct Sampled<'a> {
    pub transition: &'a Transition,
    /// r_t … r_{t+m−1}, 1 ≤ m ≤ n (the transition's own reward first).
    pub rewards: Vec<f32>,
    /// The record holding s_{t+m} (a time-out's FINAL record when the episode was cut).
    pub next: Option<&'a Transition>,
}

impl Shard {
    pub fn new(envs: usize, capacity: usize) -> Shard {
        Shard {
            rings: (0..envs)
                .map(|_| VecDeque::with_capacity(capacity))
                .collect(),
            capacity,
            last_sequence: None,
            received: 0,
            dropped: 0,
        }
    }

    /// Stores a transition from an earlier learner's dump (validated, env id in range)
    /// without counting it as received.
    pub fn refill(&mut self, t: &Transition) {
        let ring = &mut self.rings[t.header.env_id as usize];
        if ring.len() == self.capacity {
            ring.pop_front();
        }
        ring.push_back(Box::new(*t));
    }

    /// Stores a validated transition (its env id is in range), evicting the env's oldest.
    pub fn push(&mut self, t: &Transition) {
        let seq = t.header.sequence;
        self.dropped += self.behind(seq);
        self.last_sequence = Some(self.last_sequence.map_or(seq, |l| l.max(seq)));
        self.received += 1;
        self.refill(t);
    }

    /// Records of the actor before sequence `next` that never arrived: since the last one
    /// received in the same incarnation, or since the start of a newer incarnation.
    pub fn behind(&self, next: u64) -> u64 {
        match self.last_sequence {
            Some(last) if incarnation_of(last) == incarnation_of(next) => {
                next.saturating_sub(last + 1)
            }
            Some(last) if incarnation_of(last) > incarnation_of(next) => 0,
            _ => next - first_sequence(incarnation_of(next)),
        }
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.rings.iter().map(VecDeque::len).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every held transition, env by env, oldest first (for dumps).
    pub fn iter(&self) -> impl Iterator<Item = &Transition> {
        self.rings.iter().flat_map(|r| r.iter().map(|b| &**b))
    }

    /// Whether TD needs no successor: a true terminal (not a time-out).
    fn ends_td(t: &Transition) -> bool {
        let f = t.header.flags;
        f & flags::TERMINAL != 0 && f & flags::TRUNCATED == 0
    }

    fn usable(ring: &VecDeque<Box<Transition>>, i: usize) -> bool {
        let f = ring[i].header.flags;
        if f & flags::FINAL != 0 {
            return false;
        }
        if Self::ends_td(&ring[i]) {
            return true;
        }
        // A time-out's successor must be its FINAL record (it may have been dropped).
        ring.get(i + 1)
            .is_some_and(|next| f & flags::TRUNCATED == 0 || next.header.flags & flags::FINAL != 0)
    }

    /// Transitions that can be sampled now.
    pub fn usable_len(&self) -> usize {
        self.rings
            .iter()
            .map(|r| (0..r.len()).filter(|&i| Self::usable(r, i)).count())
            .sum()
    }

    /// The m-step return of `ring[i]` (a usable index), m ≤ `n`: the walk stops at a true
    /// terminal (no bootstrap), at a time-out (bootstrap from its FINAL record), after `n`
    /// rewards, or where the ring holds no further usable step (docs/METHOD.md §3, "n-step").
    fn n_step(ring: &VecDeque<Box<Transition>>, i: usize, n: usize) -> Sampled<'_> {
        let mut rewards = vec![ring[i].reward];
        let mut j = i;
        let next = loop {
            let t = &*ring[j];
            if Self::ends_td(t) {
                break None;
            }
            // `usable(ring, j)` holds here, so the successor exists.
            let next = &*ring[j + 1];
            let extend = rewards.len() < n
                && t.header.flags & flags::TRUNCATED == 0
                && Self::usable(ring, j + 1);
            if !extend {
                break Some(next);
            }
            rewards.push(next.reward);
            j += 1;
        };
        Sampled {
            transition: &ring[i],
            rewards,
            next,
        }
    }

    /// `n` usable transitions drawn uniformly with replacement, each with its one-step
    /// successor; empty when none is usable.
    pub fn sample<R: Rng>(&self, n: usize, rng: &mut R) -> Vec<Sampled<'_>> {
        self.sample_n_step(n, 1, rng)
    }

    /// As [`Shard::sample`], each with its return over up to `n_step` steps.
    pub fn sample_n_step<R: Rng>(&self, n: usize, n_step: usize, rng: &mut R) -> Vec<Sampled<'_>> {
        let index: Vec<(usize, usize)> = self
            .rings
            .iter()
            .enumerate()
            .flat_map(|(e, r)| {
                (0..r.len())
                    .filter(move |&i| Self::usable(r, i))
                    .map(move |i| (e, i))
            })
            .collect();
        if index.is_empty() {
            return Vec::new();
        }
        (0..n)
            .map(|_| {
                let (e, i) = index[rng.random_range(0..index.len())];
                Self::n_step(&self.rings[e], i, n_step.max(1))
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use xnavdp_shm_protocol::{CHUNK_LEN, DEPTH_PIXELS, RecordHeader, RewardTerms};

    fn record(env: u32, seq: u64, flags: u32) -> Transition {
        let mut header = RecordHeader::new(1, 0);
        header.env_id = env;
        header.sequence = seq;
        header.flags = flags;
        Transition {
            header,
            goal: [seq as f32, 0.0],
            pose: [0.0; 3],
            depth: [1.0; DEPTH_PIXELS],
            chunk: [[0.0; 2]; CHUNK_LEN],
            reward: 0.0,
            terms: RewardTerms::default(),
            steps: 1,
            cost_to_go: [0.0; xnavdp_shm_protocol::COST_PATCH_CELLS],
        }
    }

    #[test]
    fn rings_evict_the_oldest_and_successors_come_from_the_same_env() {
        let mut shard = Shard::new(2, 3);
        for seq in 0..10u64 {
            shard.push(&record((seq % 2) as u32, seq, 0));
        }
        assert_eq!(shard.len(), 6);
        // The newest of each env has no successor yet.
        assert_eq!(shard.usable_len(), 4);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        for s in shard.sample(50, &mut rng) {
            let next = s.next.expect("non-terminal");
            assert_eq!(next.header.env_id, s.transition.header.env_id);
            assert_eq!(next.header.sequence, s.transition.header.sequence + 2);
        }
        assert_eq!(shard.dropped, 0);
    }

    #[test]
    fn terminals_need_no_successor_time_outs_bootstrap_from_their_final_record_gaps_count() {
        let mut shard = Shard::new(1, 10);
        let time_out = flags::TERMINAL | flags::TRUNCATED;
        shard.push(&record(0, 0, flags::TERMINAL));
        shard.push(&record(0, 1, time_out));
        shard.push(&record(0, 2, flags::FINAL));
        // A time-out whose FINAL record was dropped: the next record is a new episode.
        shard.push(&record(0, 3, time_out));
        shard.push(&record(0, 5, 0));
        assert_eq!(shard.dropped, 1);
        assert_eq!(shard.usable_len(), 2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let s = shard.sample(40, &mut rng);
        for s in &s {
            match s.transition.header.sequence {
                0 => assert!(s.next.is_none()),
                1 => assert_eq!(s.next.map(|n| n.header.flags), Some(flags::FINAL)),
                seq => panic!("sampled {seq}"),
            }
        }
        assert!(s.iter().any(|s| s.next.is_some()) && s.iter().any(|s| s.next.is_none()));
        assert!(Shard::new(1, 4).sample(3, &mut rng).is_empty());
    }

    /// One env's records with rewards 1, 2, 4, … (the k-th reward 2^k) and the given flags.
    fn episode(shard: &mut Shard, flag_list: &[u32]) {
        for (k, &f) in flag_list.iter().enumerate() {
            let mut t = record(0, k as u64, f);
            t.reward = (1u32 << k) as f32;
            shard.push(&t);
        }
    }

    /// Each usable start's (rewards, the sequence it bootstraps from), by start sequence.
    fn returns(shard: &Shard, n_step: usize) -> Vec<(u64, Vec<f32>, Option<u64>)> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut seen: Vec<(u64, Vec<f32>, Option<u64>)> = shard
            .sample_n_step(200, n_step, &mut rng)
            .into_iter()
            .map(|s| {
                let next = s.next.map(|t| t.header.sequence);
                (s.transition.header.sequence, s.rewards, next)
            })
            .collect();
        seen.sort_by_key(|a| a.0);
        seen.dedup();
        seen
    }

    #[test]
    fn n_step_returns_stop_at_terminals_time_outs_and_the_ring_end() {
        let (terminal, time_out) = (flags::TERMINAL, flags::TERMINAL | flags::TRUNCATED);
        // Steps 0-2 then a true terminal at 3; a new episode 4-5 with no successor of 5 yet.
        let mut shard = Shard::new(1, 16);
        episode(&mut shard, &[0, 0, 0, terminal, 0, 0]);
        assert_eq!(
            returns(&shard, 3),
            vec![
                (0, vec![1.0, 2.0, 4.0], Some(3)),
                (1, vec![2.0, 4.0, 8.0], None),
                (2, vec![4.0, 8.0], None),
                (3, vec![8.0], None),
                // 5 has no successor: 4 bootstraps from it after one reward.
                (4, vec![16.0], Some(5)),
            ]
        );
        // n = 1 is the one-step target.
        assert_eq!(
            returns(&shard, 1),
            vec![
                (0, vec![1.0], Some(1)),
                (1, vec![2.0], Some(2)),
                (2, vec![4.0], Some(3)),
                (3, vec![8.0], None),
                (4, vec![16.0], Some(5)),
            ]
        );
        // A time-out at 2 bootstraps from its FINAL record 3 and does not run into 4.
        let mut cut = Shard::new(1, 16);
        episode(&mut cut, &[0, 0, time_out, flags::FINAL, 0, 0, 0]);
        assert_eq!(
            returns(&cut, 4),
            vec![
                (0, vec![1.0, 2.0, 4.0], Some(3)),
                (1, vec![2.0, 4.0], Some(3)),
                (2, vec![4.0], Some(3)),
                (4, vec![16.0, 32.0], Some(6)),
                (5, vec![32.0], Some(6)),
            ]
        );
    }
}
