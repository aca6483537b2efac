//! A delay line for messages that arrive late: each entry is due at a time of its own, and a
//! reader takes the newest entry that is due (an entry overtaken by a newer one is dropped
//! unread, as a servo or a leg would only ever use the newest value it has). Fixed capacity,
//! allocated once: pushing and taking allocate nothing.

/// One entry: the step it was made for, when it is due, and the value.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Entry<T> {
    origin: u64,
    due: u64,
    value: T,
}

/// What a [`DelayLine::take_due`] found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Due<T> {
    /// The step the value was made for.
    pub origin: u64,
    pub value: T,
    /// Entries it overtook, never read.
    pub superseded: u32,
}

#[derive(Clone, Debug)]
pub struct DelayLine<T> {
    entries: Vec<Entry<T>>,
    capacity: usize,
    /// Entries pushed out because the line was full.
    overflowed: u64,
}

impl<T: Copy> DelayLine<T> {
    /// A line holding up to `capacity` (at least 1) entries not yet due.
    pub fn new(capacity: usize) -> DelayLine<T> {
        let capacity = capacity.max(1);
        DelayLine {
            entries: Vec::with_capacity(capacity),
            capacity,
            overflowed: 0,
        }
    }

    /// Adds a value made for step `origin`, due at `due`. Full, the line forgets its oldest.
    pub fn push(&mut self, origin: u64, due: u64, value: T) {
        if self.entries.len() == self.capacity {
            self.entries.remove(0);
            self.overflowed += 1;
        }
        self.entries.push(Entry { origin, due, value });
    }

    /// The newest-made entry due at `now`, removed with every older one.
    pub fn take_due(&mut self, now: u64) -> Option<Due<T>> {
        let best = self
            .entries
            .iter()
            .enumerate()
            .filter(|(_, e)| e.due <= now)
            .max_by_key(|(_, e)| e.origin)
            .map(|(i, e)| (i, *e))?;
        let (_, newest) = best;
        let before = self.entries.len();
        self.entries.retain(|e| e.origin > newest.origin);
        let superseded = (before - self.entries.len() - 1) as u32;
        Some(Due {
            origin: newest.origin,
            value: newest.value,
            superseded,
        })
    }

    /// The newest-made entry due at `now`, left in the line (for values read again and again,
    /// like a neighbour's message).
    pub fn peek_due(&self, now: u64) -> Option<(u64, &T)> {
        self.entries
            .iter()
            .filter(|e| e.due <= now)
            .max_by_key(|e| e.origin)
            .map(|e| (e.origin, &e.value))
    }

    pub fn clear(&mut self) {
        self.entries.clear();
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn overflowed(&self) -> u64 {
        self.overflowed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_newest_due_entry_wins_and_hides_older_ones() {
        let mut line = DelayLine::new(8);
        line.push(0, 3, 'a');
        line.push(1, 2, 'b'); // overtakes a
        line.push(2, 9, 'c');
        assert_eq!(line.take_due(1), None);
        let d = line.take_due(3).unwrap();
        assert_eq!((d.origin, d.value, d.superseded), (1, 'b', 1));
        assert_eq!(line.len(), 1, "c is still on its way");
        assert_eq!(line.take_due(8), None);
        assert_eq!(line.take_due(9).unwrap().value, 'c');
        assert!(line.is_empty());
    }

    #[test]
    fn a_full_line_forgets_its_oldest_without_allocating() {
        let mut line = DelayLine::new(2);
        let ptr = line.entries.as_ptr();
        for i in 0..5 {
            line.push(i, 100, i);
        }
        assert_eq!(line.overflowed(), 3);
        assert_eq!(line.entries.as_ptr(), ptr);
        assert_eq!(line.peek_due(100), Some((4, &4)));
        assert_eq!(line.len(), 2, "peeking leaves the entries");
    }
}
