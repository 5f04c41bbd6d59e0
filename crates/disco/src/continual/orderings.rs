//! The task orderings of a continual run and how shards split them.

use std::str::FromStr;

use anyhow::{bail, Result};

/// Every ordering of `n` items (as indices), in lexicographic order: ordering `k` is the
/// same for every run over the same task list, so its evaluation seed is too.
pub fn orderings(n: usize) -> Vec<Vec<usize>> {
    fn extend(prefix: &mut Vec<usize>, n: usize, out: &mut Vec<Vec<usize>>) {
        if prefix.len() == n {
            out.push(prefix.clone());
            return;
        }
        for i in 0..n {
            if !prefix.contains(&i) {
                prefix.push(i);
                extend(prefix, n, out);
                prefix.pop();
            }
        }
    }
    let mut out = Vec::new();
    extend(&mut Vec::with_capacity(n), n, &mut out);
    out
}

/// A balanced subset of [`orderings`] for machines that cannot run all `n!`: a Williams
/// design, in which every task comes at every position equally often and every task directly
/// follows every other equally often (once each for even `n`, from `n` orderings; odd `n` needs
/// the `2n` rows of the square and its mirror). Forgetting depends on what comes after a task,
/// so balancing the direct successors matters as much as balancing positions. Returned as
/// indices into [`orderings`]`(n)`, ascending, so each keeps its evaluation seed.
pub fn balanced_orderings(n: usize) -> Vec<usize> {
    // First row 0, 1, n−1, 2, n−2, …; row r adds r to each entry, modulo n.
    let mut first = vec![0];
    let (mut lo, mut hi) = (1, n.saturating_sub(1));
    while first.len() < n {
        first.push(lo);
        lo += 1;
        if first.len() < n {
            first.push(hi);
            hi -= 1;
        }
    }
    let mut rows: Vec<Vec<usize>> = (0..n)
        .map(|r| first.iter().map(|&v| (v + r) % n).collect())
        .collect();
    if n % 2 == 1 {
        let mirrored: Vec<Vec<usize>> = rows
            .iter()
            .map(|r| r.iter().rev().copied().collect())
            .collect();
        rows.extend(mirrored);
    }
    let all = orderings(n);
    let mut indices: Vec<usize> = rows
        .iter()
        .map(|r| all.iter().position(|o| o == r).expect("a permutation"))
        .collect();
    indices.sort_unstable();
    indices.dedup();
    indices
}

/// `i/n`: shard `i` of `n`, taking the orderings whose first task index is `i` modulo `n`.
/// Splitting by the first task keeps every stage run in one shard (all of an ordering's
/// prefixes start with its first task).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// Whether this shard runs the orderings starting with task `first`.
    pub fn takes(self, first: usize) -> bool {
        first % self.count == self.index
    }

    /// Fails when some shard would get no ordering.
    pub fn check(self, tasks: usize) -> Result<()> {
        if self.count > tasks {
            bail!(
                "--shard {}/{}: at most {tasks} shards for {tasks} tasks (shards split the orderings by their first task)",
                self.index,
                self.count
            );
        }
        Ok(())
    }
}

impl FromStr for Shard {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        let bad = || format!("{s:?}: expected i/n with 0 <= i < n, e.g. 0/4");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn four_tasks_have_24_distinct_orderings_in_lexicographic_order() {
        let all = orderings(4);
        assert_eq!(all.len(), 24);
        assert_eq!(all[0], [0, 1, 2, 3]);
        assert_eq!(all[1], [0, 1, 3, 2]);
        assert_eq!(all[23], [3, 2, 1, 0]);
        let mut sorted = all.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted, all);
    }

    #[test]
    fn balanced_orderings_put_every_task_at_every_position_after_every_other() {
        for n in [2usize, 3, 4, 5] {
            let all = orderings(n);
            let chosen: Vec<&Vec<usize>> = balanced_orderings(n).iter().map(|&k| &all[k]).collect();
            let rows = if n % 2 == 0 { n } else { 2 * n };
            assert_eq!(chosen.len(), rows, "n = {n}");
            // Odd n: the mirror doubles every count.
            let per_position = rows / n;
            for task in 0..n {
                for pos in 0..n {
                    let count = chosen.iter().filter(|o| o[pos] == task).count();
                    assert_eq!(count, per_position, "n = {n}: task {task} at {pos}");
                }
            }
            let per_pair = per_position;
            for a in 0..n {
                for b in (0..n).filter(|&b| b != a) {
                    let count = chosen
                        .iter()
                        .filter(|o| o.windows(2).any(|w| w == [a, b]))
                        .count();
                    assert_eq!(count, per_pair, "n = {n}: {a} then {b}");
                }
            }
        }
        let all = orderings(4);
        let four: Vec<&Vec<usize>> = balanced_orderings(4).iter().map(|&k| &all[k]).collect();
        assert!(four.contains(&&vec![0, 1, 3, 2]), "{four:?}");
    }

    #[test]
    fn shards_partition_the_orderings_by_first_task() {
        let all = orderings(4);
        let shards: Vec<Shard> = (0..3).map(|i| format!("{i}/3").parse().unwrap()).collect();
        for o in &all {
            assert_eq!(shards.iter().filter(|s| s.takes(o[0])).count(), 1, "{o:?}");
        }
        assert!("4/4".parse::<Shard>().is_err());
        assert!("1/0".parse::<Shard>().is_err());
        assert!("a/2".parse::<Shard>().is_err());
        let err = "0/5".parse::<Shard>().unwrap().check(4).unwrap_err();
        assert!(err.to_string().contains("at most 4 shards"), "{err}");
    }
}
