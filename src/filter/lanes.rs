//! Structure-of-arrays state: the [`Lanes`] trait and the `lanes!` macro
//! every filter's state is declared with (a bottom module: it imports
//! nothing, so the formats in `fixed` and the protocol in `bank` both use it).
#![forbid(unsafe_code)]

/// A structure-of-arrays state: one `Vec` per quantity, each with one
/// element per axis.
pub trait Lanes {
    /// The number of axes.
    fn axes(&self) -> usize;

    /// Every lane of the `len` axes from `axis` on, from the `len` axes of
    /// `from` from `from_axis` on (all in range; the caller checks): those
    /// axes' whole state, copied, one block per lane.
    fn copy_axes(&mut self, axis: usize, from: &Self, from_axis: usize, len: usize);
}

/// Declares a [`Lanes`] state: `lanes! { /// doc  pub struct Name { /// doc
/// field: type = initial value, … } }` is a struct of one `pub(crate)
/// Vec<type>` per field, `Name::new(axes)` with every element at its initial
/// value, its [`Lanes::axes`] (the first field's length) and
/// [`Lanes::copy_axes`] (every field).
macro_rules! lanes {
    (
        $(#[$attr:meta])*
        pub struct $name:ident {
            $(#[$first_attr:meta])* $first:ident: $first_ty:ty = $first_init:expr,
            $($(#[$field_attr:meta])* $field:ident: $ty:ty = $init:expr,)*
        }
    ) => {
        $(#[$attr])*
        #[derive(Debug, Clone)]
        pub struct $name {
            $(#[$first_attr])*
            pub(crate) $first: Vec<$first_ty>,
            $($(#[$field_attr])* pub(crate) $field: Vec<$ty>,)*
        }

        impl $name {
            /// `axes` axes, each lane at its initial value.
            pub(crate) fn new(axes: usize) -> Self {
                Self {
                    $first: vec![$first_init; axes],
                    $($field: vec![$init; axes],)*
                }
            }
        }

        impl $crate::filter::lanes::Lanes for $name {
            fn axes(&self) -> usize {
                self.$first.len()
            }

            fn copy_axes(&mut self, axis: usize, from: &Self, from_axis: usize, len: usize) {
                self.$first[axis..axis + len]
                    .copy_from_slice(&from.$first[from_axis..from_axis + len]);
                $(self.$field[axis..axis + len]
                    .copy_from_slice(&from.$field[from_axis..from_axis + len]);)*
            }
        }
    };
}
pub(crate) use lanes;
