//! `iqrl plot`'s figure: reading run directories ([`data`]), drawing ([`draw`]) and
//! the font the text is drawn with ([`font`]).

pub mod data;
pub mod draw;
pub mod font;
