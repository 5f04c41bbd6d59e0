//! The task orderings of a continual run and how shards split them.

use anyhow::Result;

pub use crate::shard::Shard;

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

/// How `disco continual` cuts its orderings into shards: they are grouped by their first
/// `depth` tasks, and shard `i` takes groups `i`, `i + n`, … (in lexicographic order of the
/// prefixes). Every stage a run trains ends a prefix at least `depth` long, so with `depth`
/// the shortest prefix whose stage the run trains itself, no two shards ever train the same
/// stage: a job array's shards can run at once and one report merges them.
impl Shard {
    /// Whether this shard runs `ordering` (of `tasks` tasks) when grouping by its first
    /// `depth` tasks.
    pub fn takes(self, ordering: &[usize], depth: usize, tasks: usize) -> bool {
        let prefix = &ordering[..depth];
        let group = prefixes(tasks, depth)
            .iter()
            .position(|p| p.as_slice() == prefix)
            .expect("an ordering's prefix is a prefix of some ordering");
        self.owns(group)
    }

    /// Fails when some shard would get no ordering.
    pub fn check(self, tasks: usize, depth: usize) -> Result<()> {
        self.check_groups(
            prefixes(tasks, depth).len(),
            format_args!(
                "for {tasks} tasks (shards split the orderings by their first {depth} tasks)"
            ),
        )
    }
}

/// The distinct first-`depth`-task prefixes of [`orderings`]`(tasks)`, in lexicographic order.
fn prefixes(tasks: usize, depth: usize) -> Vec<Vec<usize>> {
    let mut out: Vec<Vec<usize>> = orderings(tasks)
        .into_iter()
        .map(|mut o| {
            o.truncate(depth);
            o
        })
        .collect();
    out.dedup();
    out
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
    fn shards_partition_the_orderings_into_groups_of_a_shared_prefix() {
        let all = orderings(4);
        for (depth, groups) in [(1, 4), (2, 12)] {
            for count in [3, groups] {
                let shards: Vec<Shard> = (0..count)
                    .map(|i| format!("{i}/{count}").parse().unwrap())
                    .collect();
                for o in &all {
                    let owners: Vec<&Shard> =
                        shards.iter().filter(|s| s.takes(o, depth, 4)).collect();
                    assert_eq!(owners.len(), 1, "depth {depth}, {count} shards: {o:?}");
                    // Orderings with the same prefix stay together.
                    for other in all.iter().filter(|p| p[..depth] == o[..depth]) {
                        assert!(owners[0].takes(other, depth, 4), "{o:?} / {other:?}");
                    }
                }
                shards.iter().for_each(|s| s.check(4, depth).unwrap());
            }
        }
        // The 12 first-two-task groups: shard 0/12 is the two orderings starting 0, 1.
        let first: Vec<&Vec<usize>> = all
            .iter()
            .filter(|o| "0/12".parse::<Shard>().unwrap().takes(o, 2, 4))
            .collect();
        assert_eq!(first, [&vec![0, 1, 2, 3], &vec![0, 1, 3, 2]]);
        assert!("4/4".parse::<Shard>().is_err());
        assert!("1/0".parse::<Shard>().is_err());
        assert!("a/2".parse::<Shard>().is_err());
        let err = "0/5".parse::<Shard>().unwrap().check(4, 1).unwrap_err();
        assert!(err.to_string().contains("at most 4 shards"), "{err}");
        let err = "0/13".parse::<Shard>().unwrap().check(4, 2).unwrap_err();
        assert!(err.to_string().contains("at most 12 shards"), "{err}");
    }
}
