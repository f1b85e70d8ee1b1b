//! The `odbot` sub-commands: argument types and the thin code that calls the library.
