//! DynaGuide's evaluation of what a rollout did: the first object interaction ("target first"
//! success, `analyze_calvin_touch.py`) and the early-stop rule (`check_state_difference`).
//!
//! Both compare the current snapshot with the episode's INITIAL one, not with the previous step,
//! so slow drift accumulates until it crosses a threshold. See `reference/dynaguide.md` §4.

use std::fmt;
use std::str::FromStr;

use crate::layout::{Block, DOOR_RANGE, DRAWER_RANGE, SWITCH_RANGE};
use crate::state::Snapshot;
use crate::task::{is_on, serde_as_name};

/// The door counts as moved once it is this far (m) from where it started.
pub const DOOR_EVENT: f32 = 0.05;
/// The drawer counts as moved once it is this far (m) from where it started.
pub const DRAWER_EVENT: f32 = 0.05;
/// The switch lever counts as moved once it is this far (m) from where it started.
pub const SWITCH_EVENT: f32 = 0.02;
/// Any change of the LED's logical state (0/1) exceeds this, i.e. the button was pressed.
pub const LED_EVENT: f32 = 0.01;
/// A block counts as displaced once its centre moved this far (m) in xy.
pub const BLOCK_MOVED: f32 = 0.001;
/// The tool must be this close (m) to a displaced block for the event to be the robot's doing,
/// not a knock-on from another object.
pub const TOUCH_RADIUS: f32 = 0.1;
/// The tighter tool radius (m) the early-stop rule uses for blocks.
pub const EARLY_STOP_RADIUS: f32 = 0.06;

/// A first interaction, as DynaGuide labels it. Blocks have one event each, whether the block
/// was then lifted, pushed or merely nudged.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Event {
    DoorLeft,
    DoorRight,
    DrawerOpen,
    DrawerClose,
    SwitchOn,
    SwitchOff,
    ButtonOn,
    ButtonOff,
    Block(Block),
}

/// An event name could not be matched; the message lists the valid ones.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown event `{name}`; valid events: {valid}", valid = Event::ALL.map(|e| e.name()).join(", "))]
pub struct UnknownEvent {
    pub name: String,
}

impl Event {
    pub const ALL: [Event; 11] = [
        Event::DoorLeft,
        Event::DoorRight,
        Event::DrawerOpen,
        Event::DrawerClose,
        Event::SwitchOn,
        Event::SwitchOff,
        Event::ButtonOn,
        Event::ButtonOff,
        Event::Block(Block::Red),
        Event::Block(Block::Blue),
        Event::Block(Block::Pink),
    ];

    pub fn name(&self) -> &'static str {
        match self {
            Event::DoorLeft => "door_left",
            Event::DoorRight => "door_right",
            Event::DrawerOpen => "drawer_open",
            Event::DrawerClose => "drawer_close",
            Event::SwitchOn => "switch_on",
            Event::SwitchOff => "switch_off",
            Event::ButtonOn => "button_on",
            Event::ButtonOff => "button_off",
            Event::Block(Block::Red) => "red_block",
            Event::Block(Block::Blue) => "blue_block",
            Event::Block(Block::Pink) => "pink_block",
        }
    }
}

impl fmt::Display for Event {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Event {
    type Err = UnknownEvent;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        Event::ALL
            .into_iter()
            .find(|e| e.name() == name)
            .ok_or_else(|| UnknownEvent {
                name: name.to_owned(),
            })
    }
}

serde_as_name!(Event);

/// The block moved more than [`BLOCK_MOVED`] in xy since `initial` while the tool is within
/// `radius` of its current centre.
fn block_touched(initial: &Snapshot, now: &Snapshot, b: Block, radius: f32) -> bool {
    let ([x0, y0, _], p) = (initial.scene.block_pos(b), now.scene.block_pos(b));
    let moved = (p[0] - x0).hypot(p[1] - y0);
    let tcp = now.proprio.tcp_pos();
    let near = (0..3).map(|i| (tcp[i] - p[i]).powi(2)).sum::<f32>().sqrt() < radius;
    moved > BLOCK_MOVED && near
}

/// The event `now` shows relative to `initial`, if any.
///
/// When several fire in the same step, the first in this order wins: blocks (red, blue, pink),
/// door, drawer, switch, LED, the order DynaGuide's analysis lists them. Such ties need two
/// objects to cross their thresholds between two control steps, which is rare.
pub fn detect(initial: &Snapshot, now: &Snapshot) -> Option<Event> {
    if let Some(b) = Block::ALL
        .into_iter()
        .find(|&b| block_touched(initial, now, b, TOUCH_RADIUS))
    {
        return Some(Event::Block(b));
    }
    let (i, n) = (&initial.scene, &now.scene);
    // (change, threshold, event when it grew, event when it shrank)
    let joints = [
        (
            n.door() - i.door(),
            DOOR_EVENT,
            Event::DoorLeft,
            Event::DoorRight,
        ),
        (
            n.drawer() - i.drawer(),
            DRAWER_EVENT,
            Event::DrawerOpen,
            Event::DrawerClose,
        ),
        (
            n.switch() - i.switch(),
            SWITCH_EVENT,
            Event::SwitchOn,
            Event::SwitchOff,
        ),
        (
            n.led() - i.led(),
            LED_EVENT,
            Event::ButtonOn,
            Event::ButtonOff,
        ),
    ];
    joints
        .into_iter()
        .find(|&(delta, threshold, _, _)| delta.abs() > threshold)
        .map(|(delta, _, grew, shrank)| if delta > 0.0 { grew } else { shrank })
}

/// The first event of an episode and the step it appeared at.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FirstEvent {
    pub event: Event,
    /// 1-based: the event was first seen in the snapshot fed after this many steps.
    pub step: usize,
}

/// Watches an episode step by step and remembers its first event ("target first" success is
/// `tracker.first().map(|f| f.event) == Some(task.event())`).
#[derive(Clone, Debug)]
pub struct FirstEventTracker {
    initial: Snapshot,
    steps: usize,
    first: Option<FirstEvent>,
}

impl FirstEventTracker {
    /// Starts watching from the episode's initial snapshot (step 0).
    pub fn new(initial: Snapshot) -> Self {
        Self {
            initial,
            steps: 0,
            first: None,
        }
    }

    /// Feeds the snapshot after the next step and returns the first event seen so far. Once an
    /// event is known, later snapshots only advance the step count.
    pub fn observe(&mut self, now: &Snapshot) -> Option<FirstEvent> {
        self.steps += 1;
        if self.first.is_none() {
            self.first = detect(&self.initial, now).map(|event| FirstEvent {
                event,
                step: self.steps,
            });
        }
        self.first
    }

    pub fn first(&self) -> Option<FirstEvent> {
        self.first
    }

    /// The snapshot the episode started from, e.g. for [`early_stop`].
    pub fn initial(&self) -> &Snapshot {
        &self.initial
    }

    /// How many snapshots have been fed.
    pub fn steps(&self) -> usize {
        self.steps
    }
}

/// DynaGuide's early stop: true once an object has clearly been interacted with.
///
/// - door, drawer, switch: the joint is on the other side of the middle of its range than it
///   started (door 0.14, drawer 0.11, switch 0.044; "above" means strictly greater);
/// - button: the LED's logical state differs from the initial one (the button's own travel is
///   ignored, its spring returns it);
/// - a block moved more than [`BLOCK_MOVED`] in xy while the tool is within
///   [`EARLY_STOP_RADIUS`] of it.
pub fn early_stop(initial: &Snapshot, now: &Snapshot) -> bool {
    let (i, n) = (&initial.scene, &now.scene);
    let crossed = |(lo, hi): (f32, f32), a: f32, b: f32| {
        let mid = 0.5 * (lo + hi);
        (a > mid) != (b > mid)
    };
    crossed(DOOR_RANGE, i.door(), n.door())
        || crossed(DRAWER_RANGE, i.drawer(), n.drawer())
        || crossed(SWITCH_RANGE, i.switch(), n.switch())
        || is_on(i.led()) != is_on(n.led())
        || Block::ALL
            .into_iter()
            .any(|b| block_touched(initial, now, b, EARLY_STOP_RADIUS))
}

/// Whether an episode ends at its first interaction (DynaGuide's evaluation) or runs to the
/// horizon (teacher collection, where what happens after first contact matters).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum EarlyStop {
    FirstMotion,
    None,
}

/// An early-stop name could not be matched; the message lists the valid ones.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown early-stop rule `{name}`; valid values: first-motion, none")]
pub struct UnknownEarlyStop {
    pub name: String,
}

impl EarlyStop {
    pub fn name(&self) -> &'static str {
        match self {
            EarlyStop::FirstMotion => "first-motion",
            EarlyStop::None => "none",
        }
    }

    /// Whether the episode should end now under this rule.
    pub fn should_stop(&self, initial: &Snapshot, now: &Snapshot) -> bool {
        match self {
            EarlyStop::FirstMotion => early_stop(initial, now),
            EarlyStop::None => false,
        }
    }
}

impl fmt::Display for EarlyStop {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for EarlyStop {
    type Err = UnknownEarlyStop;

    fn from_str(name: &str) -> Result<Self, Self::Err> {
        [EarlyStop::FirstMotion, EarlyStop::None]
            .into_iter()
            .find(|e| e.name() == name)
            .ok_or_else(|| UnknownEarlyStop {
                name: name.to_owned(),
            })
    }
}

serde_as_name!(EarlyStop);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layout;
    use crate::task::tests::{resting_scene, set_block};
    use crate::task::Task;
    use serde::de::{value, IntoDeserializer};
    use serde::Deserialize;

    fn with(base: &Snapshot, index: usize, value: f32) -> Snapshot {
        let mut s = *base;
        s.scene.0[index] = value;
        s
    }

    /// `base` with the tool `gap` metres above `b`, and `b` nudged `dx` along x.
    fn nudged(base: &Snapshot, b: Block, dx: f32, gap: f32) -> Snapshot {
        let mut s = *base;
        let [x, y, z] = base.scene.block_pos(b);
        set_block(&mut s, b, [x + dx, y, z]);
        s.proprio.0[..3].copy_from_slice(&[x + dx, y, z + gap]);
        s
    }

    #[test]
    fn joints_fire_past_their_thresholds_with_the_sign_choosing_the_event() {
        let mut base = resting_scene();
        base.scene.0[layout::DOOR] = 0.1;
        base.scene.0[layout::DRAWER] = 0.1;
        base.scene.0[layout::SWITCH] = 0.04;
        let cases = [
            (layout::DOOR, 0.151, 0.149, Event::DoorLeft),
            (layout::DOOR, 0.049, 0.051, Event::DoorRight),
            (layout::DRAWER, 0.151, 0.149, Event::DrawerOpen),
            (layout::DRAWER, 0.049, 0.051, Event::DrawerClose),
            (layout::SWITCH, 0.061, 0.059, Event::SwitchOn),
            (layout::SWITCH, 0.019, 0.021, Event::SwitchOff),
        ];
        for (index, past, short, event) in cases {
            assert_eq!(
                detect(&base, &with(&base, index, past)),
                Some(event),
                "{event}"
            );
            assert_eq!(
                detect(&base, &with(&base, index, short)),
                None,
                "{event} short"
            );
        }
        let lit = with(&base, layout::LED, 1.0);
        assert_eq!(detect(&base, &lit), Some(Event::ButtonOn));
        assert_eq!(detect(&lit, &base), Some(Event::ButtonOff));
        assert_eq!(detect(&base, &base), None);
    }

    #[test]
    fn a_block_event_needs_displacement_and_the_tool_nearby() {
        let base = resting_scene();
        let b = Block::Blue;
        assert_eq!(
            detect(&base, &nudged(&base, b, 0.002, 0.09)),
            Some(Event::Block(b))
        );
        // Moved, but the tool is 0.11 away: knocked by something else.
        assert_eq!(detect(&base, &nudged(&base, b, 0.002, 0.11)), None);
        // Tool on it, but the block has not moved enough.
        assert_eq!(detect(&base, &nudged(&base, b, 0.0005, 0.02)), None);
        // Only xy displacement counts: lifting straight up alone is not yet an event.
        let mut up = base;
        let [x, y, z] = base.scene.block_pos(b);
        set_block(&mut up, b, [x, y, z + 0.01]);
        up.proprio.0[..3].copy_from_slice(&[x, y, z + 0.01]);
        assert_eq!(detect(&base, &up), None);
    }

    #[test]
    fn simultaneous_events_resolve_in_the_documented_order() {
        let base = resting_scene();
        let both = with(&nudged(&base, Block::Pink, 0.01, 0.02), layout::DOOR, 0.2);
        assert_eq!(detect(&base, &both), Some(Event::Block(Block::Pink)));
        let joints = with(&with(&base, layout::DOOR, 0.2), layout::LED, 1.0);
        assert_eq!(detect(&base, &joints), Some(Event::DoorLeft));
    }

    #[test]
    fn tracker_keeps_the_first_event_measured_from_the_initial_state() {
        let initial = resting_scene();
        let mut tracker = FirstEventTracker::new(initial);
        // The drawer creeps 0.02 per step: no single step exceeds 0.05, the third total does.
        for step in 1..=2 {
            let now = with(&initial, layout::DRAWER, 0.02 * step as f32);
            assert_eq!(tracker.observe(&now), None);
        }
        let third = with(&initial, layout::DRAWER, 0.06);
        let first = FirstEvent {
            event: Event::DrawerOpen,
            step: 3,
        };
        assert_eq!(tracker.observe(&third), Some(first));
        // A later, different event and the drawer going back change nothing.
        assert_eq!(
            tracker.observe(&with(&initial, layout::LED, 1.0)),
            Some(first)
        );
        assert_eq!(tracker.observe(&initial), Some(first));
        assert_eq!((tracker.first(), tracker.steps()), (Some(first), 5));
        assert_eq!(
            tracker.first().map(|f| f.event),
            Some(Task::DrawerOpen.event())
        );
    }

    #[test]
    fn early_stop_fires_on_midpoint_crossings_only() {
        let closed = resting_scene();
        // Door from 0: 0.13 is far past the 0.05 event threshold but below the 0.14 midpoint.
        assert!(!early_stop(&closed, &with(&closed, layout::DOOR, 0.13)));
        assert!(early_stop(&closed, &with(&closed, layout::DOOR, 0.15)));
        // From the other side: coming down from 0.27 must go below the midpoint.
        let open = with(&closed, layout::DOOR, 0.27);
        assert!(!early_stop(&open, &with(&closed, layout::DOOR, 0.15)));
        assert!(early_stop(&open, &with(&closed, layout::DOOR, 0.13)));
        assert!(!early_stop(&closed, &with(&closed, layout::DRAWER, 0.10)));
        assert!(early_stop(&closed, &with(&closed, layout::DRAWER, 0.12)));
        assert!(!early_stop(&closed, &with(&closed, layout::SWITCH, 0.043)));
        assert!(early_stop(&closed, &with(&closed, layout::SWITCH, 0.045)));
        // Pressing the button without toggling the LED does not stop; the toggle does.
        assert!(!early_stop(&closed, &with(&closed, layout::BUTTON, 0.02)));
        assert!(early_stop(&closed, &with(&closed, layout::LED, 1.0)));
        // Blocks use the tighter 0.06 radius: 0.08 away is a first event but not a stop.
        let b = Block::Red;
        assert!(early_stop(&closed, &nudged(&closed, b, 0.002, 0.05)));
        let near = nudged(&closed, b, 0.002, 0.08);
        assert!(!early_stop(&closed, &near) && detect(&closed, &near).is_some());
        assert!(!early_stop(&closed, &closed));
    }

    #[test]
    fn early_stop_rule_parses_and_applies() {
        assert_eq!("first-motion".parse(), Ok(EarlyStop::FirstMotion));
        assert_eq!("none".parse(), Ok(EarlyStop::None));
        let msg = "first_motion".parse::<EarlyStop>().unwrap_err().to_string();
        assert!(
            msg.contains("`first_motion`") && msg.contains("first-motion, none"),
            "{msg}"
        );
        for rule in [EarlyStop::FirstMotion, EarlyStop::None] {
            assert_eq!(rule.to_string().parse(), Ok(rule));
        }
        let s = resting_scene();
        let lit = with(&s, layout::LED, 1.0);
        assert!(EarlyStop::FirstMotion.should_stop(&s, &lit));
        assert!(!EarlyStop::None.should_stop(&s, &lit));
    }

    #[test]
    fn event_names_round_trip() {
        for e in Event::ALL {
            assert_eq!(e.name().parse(), Ok(e));
            let d: value::StrDeserializer<value::Error> = e.name().into_deserializer();
            assert_eq!(Event::deserialize(d), Ok(e));
        }
        assert_eq!(Event::Block(Block::Pink).to_string(), "pink_block");
        let msg = "pink".parse::<Event>().unwrap_err().to_string();
        assert!(Event::ALL.iter().all(|e| msg.contains(e.name())), "{msg}");
    }
}
