//! The holder of the inputs the link never drops (an e-stop, link changes) while the daemon's
//! channel is full: bounded, and collapsing repeats so the daemon still learns the net state.

use crate::control::core::RemoteInput;
use crate::control::Command;
use std::collections::VecDeque;

/// Most inputs the urgent holder keeps: one e-stop and two link changes (see `hold_urgent`).
pub(super) const URGENT_MAX: usize = 3;

impl RemoteInput {
    /// Inputs that are never dropped when the daemon is busy: they wait in the holder.
    pub(super) fn is_urgent(&self) -> bool {
        matches!(
            self,
            RemoteInput::Command(Command::EstopEngage)
                | RemoteInput::LinkUp
                | RemoteInput::LinkDown
        )
    }
}

/// Adds an input to the holder of never-dropped inputs, bounded at three: an e-stop already
/// waiting absorbs another; a link change equal to the last waiting one is a repeat; a third
/// link change undoes the second (down, up, down is down).
pub(super) fn hold_urgent(urgent: &mut VecDeque<RemoteInput>, input: RemoteInput) {
    let is_link = |i: &RemoteInput| matches!(i, RemoteInput::LinkUp | RemoteInput::LinkDown);
    if input == RemoteInput::Command(Command::EstopEngage) {
        if !urgent.contains(&input) {
            urgent.push_back(input);
        }
        return;
    }
    let links: Vec<usize> = (0..urgent.len()).filter(|&i| is_link(&urgent[i])).collect();
    match links.last() {
        Some(&last) if urgent[last] == input => {}
        Some(&last) if links.len() == 2 => {
            urgent.remove(last);
        }
        _ => urgent.push_back(input),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use RemoteInput::{LinkDown, LinkUp};

    const ESTOP: RemoteInput = RemoteInput::Command(Command::EstopEngage);

    #[test]
    fn urgent_holder_stays_bounded_and_keeps_the_net_link_state() {
        let mut u = VecDeque::new();
        hold_urgent(&mut u, LinkDown);
        hold_urgent(&mut u, LinkDown);
        assert_eq!(u, [LinkDown]);
        hold_urgent(&mut u, LinkUp);
        assert_eq!(u, [LinkDown, LinkUp]);
        hold_urgent(&mut u, LinkDown);
        assert_eq!(u, [LinkDown], "down, up, down is down");
        for _ in 0..100 {
            hold_urgent(&mut u, ESTOP);
            hold_urgent(&mut u, LinkUp);
            hold_urgent(&mut u, LinkDown);
        }
        assert!(u.len() <= URGENT_MAX, "{u:?}");
        assert_eq!(u.iter().filter(|i| **i == ESTOP).count(), 1);
        assert_eq!(u.iter().rev().find(|i| **i != ESTOP), Some(&LinkDown));
    }
}
