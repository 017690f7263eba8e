//! The few functions of LinuxCNC's HAL library (`liblinuxcnchal.so`, header
//! `/usr/include/linuxcnc/hal.h`) that a userspace component needs: create
//! the component, make pins, say it is ready, exit. Declared by hand (no
//! bindgen, no LinuxCNC source tree); a test compiles a C program against the
//! installed `hal.h` and checks every constant and size used here.
//!
//! A HAL pin is a pointer, kept in HAL shared memory (`hal_malloc`), to the
//! pin's value: HAL points it at the value of the signal the pin is `net`ted
//! to, and re-points it when the pin is linked or unlinked. So every access
//! reads the pointer anew, and both reads are volatile (realtime threads in
//! another process write the same memory).

use core::marker::PhantomData;
use std::ffi::{CString, c_char, c_int, c_long, c_void};

/// `HAL_NAME_LEN`: the longest name of a component, pin or signal.
pub const HAL_NAME_LEN: usize = 47;
/// `hal_pin_dir_t::HAL_IN`.
const HAL_IN: c_int = 16;
/// `hal_pin_dir_t::HAL_OUT`.
const HAL_OUT: c_int = 32;

#[link(name = "linuxcnchal")]
unsafe extern "C" {
    fn hal_init(name: *const c_char) -> c_int;
    fn hal_exit(comp_id: c_int) -> c_int;
    fn hal_ready(comp_id: c_int) -> c_int;
    fn hal_malloc(size: c_long) -> *mut c_void;
    fn hal_pin_bit_new(
        name: *const c_char,
        dir: c_int,
        data_ptr_addr: *mut *mut u8,
        comp_id: c_int,
    ) -> c_int;
    fn hal_pin_float_new(
        name: *const c_char,
        dir: c_int,
        data_ptr_addr: *mut *mut f64,
        comp_id: c_int,
    ) -> c_int;
    fn hal_pin_u32_new(
        name: *const c_char,
        dir: c_int,
        data_ptr_addr: *mut *mut u32,
        comp_id: c_int,
    ) -> c_int;
    fn hal_pin_s32_new(
        name: *const c_char,
        dir: c_int,
        data_ptr_addr: *mut *mut i32,
        comp_id: c_int,
    ) -> c_int;
}

/// A HAL call that failed: what, and the (negative errno) code it returned.
#[derive(Debug)]
pub struct HalError {
    what: String,
    code: c_int,
}

impl core::fmt::Display for HalError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let why = match -self.code {
            libc::EINVAL => "invalid argument (a name already taken, or too long?)".to_owned(),
            libc::ENOMEM => "HAL shared memory is full".to_owned(),
            libc::EPERM => "HAL is locked (halcmd lock)".to_owned(),
            e => std::io::Error::from_raw_os_error(e).to_string(),
        };
        write!(f, "{} failed: {} ({})", self.what, why, self.code)
    }
}

impl std::error::Error for HalError {}

fn c_name(name: &str) -> Result<CString, HalError> {
    if name.len() > HAL_NAME_LEN {
        return Err(HalError {
            what: format!(
                "name `{name}` ({} bytes, HAL allows {HAL_NAME_LEN})",
                name.len()
            ),
            code: -libc::EINVAL,
        });
    }
    CString::new(name).map_err(|_| HalError {
        what: format!("name `{name}` (contains a NUL)"),
        code: -libc::EINVAL,
    })
}

/// A userspace HAL component: `hal_init` on creation, `hal_exit` on drop.
/// Its pins borrow it, so none outlives it.
#[derive(Debug)]
pub struct Component {
    id: c_int,
    name: String,
}

impl Component {
    /// `hal_init(name)`. Fails when no HAL is running (start it with `halrun`
    /// or LinuxCNC) or the name is taken.
    pub fn new(name: &str) -> Result<Self, HalError> {
        let c = c_name(name)?;
        // SAFETY: `c` is a valid NUL-terminated string that outlives the call.
        let id = unsafe { hal_init(c.as_ptr()) };
        if id <= 0 {
            return Err(HalError {
                what: format!("hal_init(\"{name}\") (is HAL running? start it with halrun)"),
                code: id,
            });
        }
        Ok(Self {
            id,
            name: name.to_owned(),
        })
    }

    /// The component's name: every pin is `<name>.<pin>`.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// `hal_ready`: `loadusr -W` returns and the pins may be netted.
    pub fn ready(&self) -> Result<(), HalError> {
        // SAFETY: `self.id` is the id `hal_init` returned and `hal_exit` has not been called.
        let rc = unsafe { hal_ready(self.id) };
        if rc != 0 {
            return Err(HalError {
                what: format!("hal_ready({})", self.name),
                code: rc,
            });
        }
        Ok(())
    }

    /// The pointer slot of a new pin, in HAL shared memory.
    fn slot<T>(&self, full: &str) -> Result<*mut *mut T, HalError> {
        // SAFETY: hal_malloc returns HAL shared memory of at least `size` bytes,
        // aligned for any type (it rounds to 8), or null when full.
        let slot = unsafe { hal_malloc(core::mem::size_of::<*mut T>() as c_long) };
        if slot.is_null() {
            return Err(HalError {
                what: format!("hal_malloc for pin {full}"),
                code: -libc::ENOMEM,
            });
        }
        Ok(slot.cast())
    }

    fn pin<T: PinType>(&self, pin: &str, dir: c_int) -> Result<Pin<'_, T>, HalError> {
        let full = format!("{}.{pin}", self.name);
        let c = c_name(&full)?;
        let slot = self.slot::<T::Raw>(&full)?;
        // SAFETY: `c` is a valid C string; `slot` is HAL shared memory big enough for
        // one pointer; `self.id` is live. HAL writes the pin's value address into `slot`.
        let rc = unsafe { T::new_pin(c.as_ptr(), dir, slot, self.id) };
        if rc != 0 {
            return Err(HalError {
                what: format!("making pin {full}"),
                code: rc,
            });
        }
        Ok(Pin {
            slot,
            _comp: PhantomData,
        })
    }

    /// An input pin `<name>.<pin>`.
    pub fn input<T: PinType>(&self, pin: &str) -> Result<Pin<'_, T>, HalError> {
        self.pin(pin, HAL_IN)
    }

    /// An output pin `<name>.<pin>`.
    pub fn output<T: PinType>(&self, pin: &str) -> Result<Pin<'_, T>, HalError> {
        self.pin(pin, HAL_OUT)
    }
}

impl Drop for Component {
    fn drop(&mut self) {
        // SAFETY: `self.id` came from `hal_init`; no pin outlives `self` (they borrow it).
        unsafe { hal_exit(self.id) };
    }
}

/// A HAL pin type: `bool` (bit), `f64` (float), `u32`, `i32` (s32).
pub trait PinType: Copy {
    /// The value as HAL stores it.
    type Raw: Copy;
    /// The `hal_pin_*_new` of this type.
    ///
    /// # Safety
    /// As `hal_pin_*_new`: a valid C string, a pointer slot in HAL shared memory, a live id.
    unsafe fn new_pin(
        name: *const c_char,
        dir: c_int,
        slot: *mut *mut Self::Raw,
        id: c_int,
    ) -> c_int;
    /// From HAL's representation.
    fn from_raw(raw: Self::Raw) -> Self;
    /// To HAL's representation.
    fn to_raw(self) -> Self::Raw;
}

macro_rules! pin_type {
    ($t:ty, $raw:ty, $new:ident, $from:expr, $to:expr) => {
        impl PinType for $t {
            type Raw = $raw;
            unsafe fn new_pin(
                name: *const c_char,
                dir: c_int,
                slot: *mut *mut $raw,
                id: c_int,
            ) -> c_int {
                // SAFETY: forwarded from the caller's contract.
                unsafe { $new(name, dir, slot, id) }
            }
            fn from_raw(raw: $raw) -> Self {
                $from(raw)
            }
            fn to_raw(self) -> $raw {
                $to(self)
            }
        }
    };
}

// hal_bit_t is a C `bool` (one byte); read as a byte so that any value is defined.
pin_type!(bool, u8, hal_pin_bit_new, |r: u8| r != 0, u8::from);
pin_type!(f64, f64, hal_pin_float_new, |r| r, |v| v);
pin_type!(u32, u32, hal_pin_u32_new, |r| r, |v| v);
pin_type!(i32, i32, hal_pin_s32_new, |r| r, |v| v);

/// One pin of a [`Component`].
#[derive(Debug)]
pub struct Pin<'c, T: PinType> {
    slot: *mut *mut T::Raw,
    _comp: PhantomData<&'c Component>,
}

impl<T: PinType> Pin<'_, T> {
    /// The pin's value now.
    pub fn get(&self) -> T {
        // SAFETY: `slot` is the HAL shared-memory pointer slot of a live pin (the component
        // outlives `self`); HAL keeps it pointing at a valid value of the pin's type.
        unsafe {
            T::from_raw(core::ptr::read_volatile(
                core::ptr::read_volatile(self.slot).cast_const(),
            ))
        }
    }

    /// Sets the pin's value (meaningful for output pins).
    pub fn set(&self, value: T) {
        // SAFETY: as in `get`; the value is written in HAL's representation.
        unsafe { core::ptr::write_volatile(core::ptr::read_volatile(self.slot), value.to_raw()) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::process::Command;

    /// Compiles a C program against the installed hal.h that prints the constants and
    /// sizes this module hard-codes, and compares.
    #[test]
    fn constants_match_the_installed_hal_h_works() {
        let dir = std::env::temp_dir().join(format!("ee-hal-abi-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let src = dir.join("abi.c");
        std::fs::write(
            &src,
            r#"#include <stdio.h>
#include <rtapi.h>
#include <hal.h>
int main(void) {
    printf("%d %d %d %zu %zu %zu %zu %zu\n", HAL_IN, HAL_OUT, HAL_NAME_LEN,
        sizeof(hal_bit_t), sizeof(hal_float_t), sizeof(hal_u32_t), sizeof(hal_s32_t),
        sizeof(hal_pin_dir_t));
    return 0;
}
"#,
        )
        .unwrap();
        let exe = dir.join("abi");
        let out = Command::new("cc")
            .args(["-DULAPI", "-I/usr/include/linuxcnc", "-o"])
            .arg(&exe)
            .arg(&src)
            .output()
            .expect("cc (gcc) is needed for this test");
        assert!(
            out.status.success(),
            "compiling against /usr/include/linuxcnc/hal.h: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let printed = Command::new(&exe).output().unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(
            String::from_utf8_lossy(&printed.stdout).trim(),
            format!(
                "{HAL_IN} {HAL_OUT} {HAL_NAME_LEN} 1 {} {} {} {}",
                core::mem::size_of::<f64>(),
                core::mem::size_of::<u32>(),
                core::mem::size_of::<i32>(),
                core::mem::size_of::<c_int>()
            )
        );
    }

    #[test]
    fn long_names_are_refused_before_hal_works() {
        let e = c_name(&"x".repeat(48)).unwrap_err();
        assert!(e.to_string().contains("HAL allows 47"), "{e}");
        assert!(c_name(&"x".repeat(47)).is_ok());
    }
}
