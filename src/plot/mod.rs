//! `iqrl plot`'s figure and `iqrl report`'s table: reading run directories ([`data`])
//! and recorded runs ([`recorded`]), drawing ([`draw`]) and the font the text is drawn
//! with ([`font`]).

pub mod data;
pub mod draw;
pub mod font;
pub mod recorded;
