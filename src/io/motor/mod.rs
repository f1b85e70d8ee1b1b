//! Motor controller link: the serial line protocol (sans-IO codec); the serial, mock and
//! simulator backends plug in beside it.

pub mod health;
pub mod link;
pub mod orders;
pub mod protocol;
