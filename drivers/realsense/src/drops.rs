//! Frame-number bookkeeping per stream: a gap in a stream's frame numbers is frames the camera
//! or the SDK dropped before they reached us.

/// How a frame number relates to the previous one of the same stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameOrder {
    /// The first frame of the stream, or the one after the previous.
    Next,
    /// `n` frames are missing before this one.
    Gap(u64),
    /// The same frame number again: librealsense's syncer re-delivers the newest frame of a
    /// slow stream in later frame sets (seen with pose frames). Not new data: skip it.
    Repeat,
    /// The number went backwards: the camera restarted its counter (hardware reset, a
    /// reopened device, a bag played again). Counting restarts from here.
    Restart,
}

/// Counts dropped, repeated and restarted frames of one stream.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FrameGapCounter {
    last: Option<u64>,
    /// Frames missing over all gaps.
    pub dropped: u64,
    pub repeated: u64,
    pub restarts: u64,
    /// New frames seen (not repeats).
    pub frames: u64,
}

impl FrameGapCounter {
    pub fn observe(&mut self, frame_number: u64) -> FrameOrder {
        let order = match self.last {
            None => FrameOrder::Next,
            Some(last) if frame_number == last => FrameOrder::Repeat,
            Some(last) if frame_number < last => FrameOrder::Restart,
            Some(last) if frame_number == last + 1 => FrameOrder::Next,
            Some(last) => FrameOrder::Gap(frame_number - last - 1),
        };
        match order {
            FrameOrder::Repeat => self.repeated += 1,
            FrameOrder::Restart => self.restarts += 1,
            FrameOrder::Gap(n) => self.dropped += n,
            FrameOrder::Next => {}
        }
        if order != FrameOrder::Repeat {
            self.frames += 1;
            self.last = Some(frame_number);
        }
        order
    }

    pub fn last(&self) -> Option<u64> {
        self.last
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn gaps_repeats_and_restarts() {
        let mut c = FrameGapCounter::default();
        let seq = [5, 6, 9, 9, 10, 2, 3];
        let got: Vec<_> = seq.iter().map(|&n| c.observe(n)).collect();
        use FrameOrder::*;
        assert_eq!(got, [Next, Next, Gap(2), Repeat, Next, Restart, Next]);
        assert_eq!((c.dropped, c.repeated, c.restarts, c.frames), (2, 1, 1, 6));
    }

    proptest! {
        /// Any increasing sequence: drops are exactly the numbers missing between first and last.
        #[test]
        fn drops_are_the_missing_numbers(mut ns in proptest::collection::btree_set(0u64..10_000, 1..200)) {
            let v: Vec<u64> = std::mem::take(&mut ns).into_iter().collect();
            let mut c = FrameGapCounter::default();
            for &n in &v { c.observe(n); }
            let span = v.last().unwrap() - v[0] + 1;
            prop_assert_eq!(c.dropped, span - v.len() as u64);
            prop_assert_eq!(c.frames, v.len() as u64);
        }
    }
}
