//! A camera frame's pixels in one shared, immutable allocation with room reserved in front of
//! them.
//!
//! Why: the recorder's file writer (the `mcap` crate) takes a message as one contiguous slice,
//! and a `sensor_msgs/Image` message is a header of some 80 bytes followed by the pixels. With the
//! pixels alone in their buffer, every frame was copied once into a message buffer behind its
//! header and then once more into the file's chunk. With room in front, the recorder writes the
//! header there and hands header and pixels to the writer as one slice: the one copy left is the
//! one into the chunk.
//!
//! The trade-off: [`HEAD_ROOM`] bytes more per frame (0.03 % of a 640x480 depth frame), and the
//! room is one per buffer, so a frame written by two writers at the same moment (the same pooled
//! frame recorded by two devices) has it for one of them only: [`FrameBuf::with_prefix`] tells
//! the other, which then copies as before. Pixels are never written after construction, so
//! clones (a live preview, the recorder's queue) share them freely.
//!
//! Drivers and the simulator build frames with [`FrameBuf::new`] (filled in place) or
//! [`FrameBuf::copy_from_slice`] (the one copy out of an SDK's buffer): both have the room.

use std::alloc::{self, Layout};
use std::ptr::NonNull;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Room in front of the pixels of a frame built by [`FrameBuf::new`] and its siblings: a
/// `sensor_msgs/Image` header with a `frame_id` of up to about 170 bytes fits.
pub const HEAD_ROOM: usize = 256;

/// Alignment of the allocation; the pixels start at `room` bytes into it, 16-aligned with
/// [`HEAD_ROOM`] (16 is what the system allocator gives without an aligned-allocation call,
/// and what a consumer viewing depth as `u16` needs).
const ALIGN: usize = 16;

/// A frame's pixels, shared (a clone is a reference count), with room in front for a header.
/// Dereferences to the pixels.
#[derive(Clone)]
pub struct FrameBuf(Arc<Inner>);

struct Inner {
    /// `room + len` bytes, or dangling when both are 0.
    ptr: NonNull<u8>,
    room: usize,
    len: usize,
    /// Held while one caller of `with_prefix` writes the room and reads it back.
    busy: AtomicBool,
}

// SAFETY: the pixels are written only before the buffer is shared (in the constructors) and the
// room only by the one caller that holds `busy`, so shared access from any thread reads bytes
// nobody writes at the same time.
unsafe impl Send for Inner {}
unsafe impl Sync for Inner {}

impl Inner {
    fn layout(room: usize, len: usize) -> Layout {
        let size = room.checked_add(len).expect("frame size overflows usize");
        Layout::from_size_align(size, ALIGN).expect("frame size overflows isize")
    }

    /// An allocation of `room + len` bytes; zeroed if asked (calloc: free for the fresh pages a
    /// large frame gets).
    fn alloc(room: usize, len: usize, zeroed: bool) -> Inner {
        let layout = Self::layout(room, len);
        let ptr = if layout.size() == 0 {
            NonNull::dangling()
        } else {
            // SAFETY: the layout's size is non-zero.
            let p = unsafe { if zeroed { alloc::alloc_zeroed(layout) } else { alloc::alloc(layout) } };
            NonNull::new(p).unwrap_or_else(|| alloc::handle_alloc_error(layout))
        };
        Inner { ptr, room, len, busy: AtomicBool::new(false) }
    }
}

impl Drop for Inner {
    fn drop(&mut self) {
        let layout = Self::layout(self.room, self.len);
        if layout.size() != 0 {
            // SAFETY: allocated in `Inner::alloc` with this layout.
            unsafe { alloc::dealloc(self.ptr.as_ptr(), layout) };
        }
    }
}

/// Releases the room when dropped (also when the caller's closure panics).
struct RoomGuard<'a>(&'a AtomicBool);

impl Drop for RoomGuard<'_> {
    fn drop(&mut self) {
        self.0.store(false, Ordering::Release);
    }
}

impl FrameBuf {
    /// `len` bytes of pixels, zeroed and then filled by `fill`, with [`HEAD_ROOM`] in front.
    pub fn new(len: usize, fill: impl FnOnce(&mut [u8])) -> FrameBuf {
        FrameBuf::with_room(HEAD_ROOM, len, fill)
    }

    /// As [`FrameBuf::new`] with `room` bytes in front (0: a frame that always takes the
    /// copying path).
    pub fn with_room(room: usize, len: usize, fill: impl FnOnce(&mut [u8])) -> FrameBuf {
        let inner = Inner::alloc(room, len, true);
        // SAFETY: the allocation holds `room + len` zeroed bytes and is not shared yet; if `fill`
        // panics, `inner` frees it.
        fill(unsafe { std::slice::from_raw_parts_mut(inner.ptr.as_ptr().add(room), len) });
        FrameBuf(Arc::new(inner))
    }

    /// A copy of `pixels` with [`HEAD_ROOM`] in front (the one copy out of a borrowed buffer).
    pub fn copy_from_slice(pixels: &[u8]) -> FrameBuf {
        let inner = Inner::alloc(HEAD_ROOM, pixels.len(), false);
        // SAFETY: the allocation holds `HEAD_ROOM + pixels.len()` bytes, is ours alone and does
        // not overlap `pixels`; the room is zeroed so every byte is initialised.
        unsafe {
            std::ptr::write_bytes(inner.ptr.as_ptr(), 0, HEAD_ROOM);
            std::ptr::copy_nonoverlapping(pixels.as_ptr(), inner.ptr.as_ptr().add(HEAD_ROOM), pixels.len());
        }
        FrameBuf(Arc::new(inner))
    }

    /// Whether both are the same frame (one allocation), as `Arc::ptr_eq`.
    pub fn ptr_eq(a: &FrameBuf, b: &FrameBuf) -> bool {
        Arc::ptr_eq(&a.0, &b.0)
    }

    /// Bytes of room in front of the pixels.
    pub fn room(&self) -> usize {
        self.0.room
    }

    /// Writes `prefix` into the room right in front of the pixels and gives `f` the prefix and
    /// the pixels as one slice. `None` (and `f` not called) when the prefix does not fit the room
    /// or another caller is using the room at this moment: the caller then has to copy.
    pub fn with_prefix<R>(&self, prefix: &[u8], f: impl FnOnce(&[u8]) -> R) -> Option<R> {
        let inner = &*self.0;
        if prefix.len() > inner.room {
            return None;
        }
        inner.busy.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).ok()?;
        let _guard = RoomGuard(&inner.busy);
        let start = inner.room - prefix.len();
        // SAFETY: `busy` is ours, so no one else reads or writes the room; the prefix goes into
        // the room only (never the pixels, which others may be reading), and the slice handed out
        // lives only inside `f`, before the guard releases the room.
        let message = unsafe {
            let at = inner.ptr.as_ptr().add(start);
            std::ptr::copy_nonoverlapping(prefix.as_ptr(), at, prefix.len());
            std::slice::from_raw_parts(at, prefix.len() + inner.len)
        };
        Some(f(message))
    }
}

impl std::ops::Deref for FrameBuf {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        let inner = &*self.0;
        // SAFETY: `len` initialised bytes at `room`, never written while shared.
        unsafe { std::slice::from_raw_parts(inner.ptr.as_ptr().add(inner.room), inner.len) }
    }
}

impl AsRef<[u8]> for FrameBuf {
    fn as_ref(&self) -> &[u8] {
        self
    }
}

impl From<&[u8]> for FrameBuf {
    fn from(pixels: &[u8]) -> FrameBuf {
        FrameBuf::copy_from_slice(pixels)
    }
}

/// One copy, as `Arc<[u8]>::from(Vec)` makes too (the room cannot be added in place).
impl From<Vec<u8>> for FrameBuf {
    fn from(pixels: Vec<u8>) -> FrameBuf {
        FrameBuf::copy_from_slice(&pixels)
    }
}

impl PartialEq for FrameBuf {
    fn eq(&self, other: &FrameBuf) -> bool {
        **self == **other
    }
}

impl Eq for FrameBuf {}

impl std::fmt::Debug for FrameBuf {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "FrameBuf({} bytes, {} of room)", self.0.len, self.0.room)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_prefix_goes_right_in_front_of_the_pixels_and_the_pixels_stay() {
        let b = FrameBuf::new(1000, |p| p.iter_mut().enumerate().for_each(|(i, x)| *x = i as u8));
        let pixels: Vec<u8> = (0..1000).map(|i| i as u8).collect();
        assert_eq!(&b[..], &pixels[..]);
        assert_eq!(b.as_ptr() as usize % ALIGN, 0);
        for n in [0usize, 1, 3, 80, HEAD_ROOM] {
            let prefix: Vec<u8> = (0..n).map(|i| 200u8.wrapping_add(i as u8)).collect();
            let got = b.with_prefix(&prefix, |m| m.to_vec()).unwrap();
            assert_eq!(got, [&prefix[..], &pixels[..]].concat(), "prefix of {n}");
            assert_eq!(&b[..], &pixels[..]);
        }
        assert_eq!(b.with_prefix(&[0; HEAD_ROOM + 1], |_| ()), None);
        assert_eq!(FrameBuf::with_room(0, 4, |_| ()).with_prefix(&[1], |_| ()), None);
        assert_eq!(FrameBuf::with_room(0, 4, |_| ()).with_prefix(&[], |m| m.to_vec()), Some(vec![0; 4]));
    }

    #[test]
    fn copies_and_conversions_have_the_room_and_the_same_pixels() {
        let v = vec![9u8, 8, 7];
        for b in [FrameBuf::copy_from_slice(&v), FrameBuf::from(&v[..]), FrameBuf::from(v.clone())] {
            assert_eq!((&b[..], b.room()), (&v[..], HEAD_ROOM));
            assert_eq!(b.with_prefix(&[1, 2], |m| m.to_vec()), Some(vec![1, 2, 9, 8, 7]));
        }
        let empty = FrameBuf::with_room(0, 0, |_| ());
        assert!(empty.is_empty());
        assert_eq!(empty.with_prefix(&[], |m| m.len()), Some(0));
        assert_eq!(FrameBuf::from(Vec::new()).with_prefix(&[5], |m| m.to_vec()), Some(vec![5]));
    }

    #[test]
    fn a_room_in_use_is_refused_to_a_second_caller_and_released_after_a_panic() {
        let b = FrameBuf::new(8, |p| p.fill(3));
        let clone = b.clone();
        assert!(FrameBuf::ptr_eq(&b, &clone) && !FrameBuf::ptr_eq(&b, &FrameBuf::from(&b[..])));
        let inner = b.with_prefix(&[1], |m| {
            assert_eq!(m, &[1, 3, 3, 3, 3, 3, 3, 3, 3]);
            clone.with_prefix(&[2], |_| ())
        });
        assert_eq!(inner, Some(None));
        let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| b.with_prefix(&[4], |_| panic!("writer failed"))));
        assert!(caught.is_err());
        assert_eq!(clone.with_prefix(&[6], |m| m[0]), Some(6));
    }

    #[test]
    fn threads_sharing_one_frame_each_get_their_own_prefix_or_none() {
        let b = FrameBuf::new(64 << 10, |p| p.fill(0xab));
        let threads: Vec<_> = (0..4u8)
            .map(|t| {
                let b = b.clone();
                std::thread::spawn(move || {
                    let (mut got, mut refused) = (0u32, 0u32);
                    for k in 0..2000u32 {
                        let prefix = [t; 16].map(|x| x ^ k as u8);
                        match b.with_prefix(&prefix, |m| m[..16] == prefix && m[16..].iter().all(|&x| x == 0xab)) {
                            Some(ok) => {
                                assert!(ok, "thread {t}, round {k}: another thread's bytes in the message");
                                got += 1;
                            }
                            None => refused += 1,
                        }
                    }
                    (got, refused)
                })
            })
            .collect();
        let (got, refused) = threads.into_iter().map(|t| t.join().unwrap()).fold((0, 0), |a, r| (a.0 + r.0, a.1 + r.1));
        assert_eq!(got + refused, 8000);
        assert!(got > 0);
    }
}
