//! The `rs2_create_context` compatibility shim: stock realsense-rust 1.3.0 on librealsense 2.53.1.
//!
//! Why: realsense-rust 1.3.0 (realsense-sys 2.56.5) calls `rs2_create_context(25605, ..)`, and
//! librealsense refuses an application compiled for a newer minor version than itself ("API
//! version mismatch"). 2.53.1 is the last release that drives the T265, so the box needs it.
//! Nothing else differs for what 1.3.0 calls: every `rs2_*` function it references exists in
//! 2.53.1, and the enums and structs it uses are unchanged (checked in
//! ../shared/reference/realsense-sdk.md §1.3 and the addendum).
//!
//! How: this crate defines an exported, unmangled `rs2_create_context`. A definition in the
//! executable takes precedence over the shared library's, so realsense-rust's call lands here;
//! the real function is found with `dlsym(RTLD_NEXT, ..)` and called with the runtime's own API
//! version when [`forwarded_api_version`] allows it (a newer minor of the same major, on a
//! runtime from 2.53.0 on), otherwise unchanged. On 2.56.x it forwards 25605 as is.
//!
//! Limits: one definition per binary; dynamic linking only (a static librealsense would clash);
//! Linux/glibc. A binary gets the shim only if it links this crate's object that defines it:
//! [`ensure_linked`] (called by [`super::new_context`]) references it, and [`calls`] lets a test
//! assert it ran. Only the version check is bypassed: features newer than 2.53 must not be used
//! on a 2.53 runtime; realsense-rust is pinned to `=1.3.0` for this reason.

use std::ffi::{c_int, c_void};
use std::sync::atomic::{AtomicI32, AtomicU64, Ordering};
use std::sync::OnceLock;

use realsense_sys as sys;

use crate::time::forwarded_api_version;

type CreateContext = unsafe extern "C" fn(c_int, *mut *mut sys::rs2_error) -> *mut sys::rs2_context;

static CALLS: AtomicU64 = AtomicU64::new(0);
static LAST_REQUESTED: AtomicI32 = AtomicI32::new(0);
static LAST_FORWARDED: AtomicI32 = AtomicI32::new(0);
static REAL: OnceLock<usize> = OnceLock::new();

/// The library's own `rs2_create_context`, the next definition after this binary's.
fn real() -> Option<CreateContext> {
    let addr = *REAL.get_or_init(|| {
        // SAFETY: dlsym with a NUL-terminated name; RTLD_NEXT searches the objects loaded after
        // this one, where librealsense2 is.
        unsafe { libc::dlsym(libc::RTLD_NEXT, c"rs2_create_context".as_ptr()) as usize }
    });
    // SAFETY: a non-null address of `rs2_create_context` in librealsense2, whose signature is
    // the one realsense-sys declares.
    (addr != 0).then(|| unsafe { std::mem::transmute::<usize, CreateContext>(addr) })
}

/// True when the real `rs2_create_context` was found (librealsense2 is loaded).
pub fn real_found() -> bool {
    real().is_some()
}

/// How often the shim ran in this process.
pub fn calls() -> u64 {
    CALLS.load(Ordering::SeqCst)
}

/// (requested, forwarded) API versions of the last call; (0, 0) before the first.
pub fn last_versions() -> (i32, i32) {
    (LAST_REQUESTED.load(Ordering::SeqCst), LAST_FORWARDED.load(Ordering::SeqCst))
}

/// Makes the linker keep the shim's definition in every binary that opens a context through
/// this crate (an object file no symbol is taken from is not linked).
pub fn ensure_linked() {
    std::hint::black_box(rs2_create_context as CreateContext as *const c_void);
}

/// The shim itself; see the module documentation.
///
/// # Safety
/// Same contract as librealsense's `rs2_create_context`.
#[no_mangle]
pub unsafe extern "C" fn rs2_create_context(api_version: c_int, error: *mut *mut sys::rs2_error) -> *mut sys::rs2_context {
    CALLS.fetch_add(1, Ordering::SeqCst);
    let Some(real) = real() else {
        // Unreachable while librealsense2 is a NEEDED library of the binary; callers check
        // `real_found` first so this null is never unwrapped.
        tracing::error!("rs2_create_context shim: librealsense2's own rs2_create_context not found");
        return std::ptr::null_mut();
    };
    let mut err = std::ptr::null_mut::<sys::rs2_error>();
    let runtime = sys::rs2_get_api_version(&mut err);
    if !err.is_null() {
        sys::rs2_free_error(err);
    }
    let forwarded = forwarded_api_version(api_version, runtime);
    LAST_REQUESTED.store(api_version, Ordering::SeqCst);
    LAST_FORWARDED.store(forwarded, Ordering::SeqCst);
    real(forwarded, error)
}
