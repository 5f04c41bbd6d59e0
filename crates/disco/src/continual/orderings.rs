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
