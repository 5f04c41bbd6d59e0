//! `--shard i/n`: one of `n` side-by-side parts of a sweep (a cluster job array's task, or
//! one part at a time on a small machine).
//!
//! Every sharded command (`disco continual`, `disco pipeline`, `disco multitask`,
//! `disco eval`) follows one rule: its work is cut into groups that never train or write the
//! same stage, numbered in a fixed order, and shard `i` takes groups `i`, `i + n`, `i + 2n`, …
//! So shards can run at once, any of them can be rerun after a failure (what it finished is
//! skipped, as in an unsharded rerun), and their results land in one tree that a single
//! report merges. What a group is belongs to each command (an ordering prefix, a task and
//! seed, a student, a cell); this type only says which groups are whose.

use std::fmt;
use std::str::FromStr;

use anyhow::{bail, Result};

/// `i/n`: shard `i` (0-based) of `n`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// Whether this shard takes group `group` (its position in the command's fixed order).
    pub fn owns(self, group: usize) -> bool {
        group % self.count == self.index
    }

    /// Fails when some shard would get nothing: more shards than `groups`. `why` finishes the
    /// message (`for 4 tasks × 2 seeds …`), so the error names what the groups are.
    pub fn check_groups(self, groups: usize, why: impl fmt::Display) -> Result<()> {
        if self.count > groups {
            bail!("--shard {self}: at most {groups} shards {why}");
        }
        Ok(())
    }
}

/// Whether `shard` (none: the whole sweep) takes group `group`.
pub fn owns(shard: Option<Shard>, group: usize) -> bool {
    shard.is_none_or(|s| s.owns(group))
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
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
    fn shards_split_groups_round_robin_and_refuse_bad_values() {
        let shards: Vec<Shard> = (0..3).map(|i| format!("{i}/3").parse().unwrap()).collect();
        for group in 0..10 {
            let owners = shards.iter().filter(|s| s.owns(group)).count();
            assert_eq!(owners, 1, "group {group}");
        }
        assert!(shards[1].owns(4) && !shards[1].owns(5));
        assert!(owns(None, 7));
        for bad in ["0/0", "5/4", "4/4", "1/0", "a/2", "2", "-1/3"] {
            let err = bad.parse::<Shard>().unwrap_err();
            assert!(err.contains(bad) && !err.contains('\n'), "{err}");
        }
        assert_eq!(" 1 / 3 ".parse::<Shard>().unwrap(), shards[1]);
        let err = shards[0].check_groups(2, "for 2 cells").unwrap_err();
        assert_eq!(err.to_string(), "--shard 0/3: at most 2 shards for 2 cells");
        shards[0].check_groups(3, "for 3 cells").unwrap();
    }
}
