//! The font of plot text. plotters draws text with ab_glyph from a TrueType file that
//! the system provides: DejaVu Sans from Debian's `fonts-dejavu-core` (scripts/setup
//! installs it), or the file named by `IQRL_FONT`.

use std::path::PathBuf;

use anyhow::{bail, Context};
use plotters::style::FontStyle;

/// Where DejaVu Sans is on Debian and other common systems.
const CANDIDATES: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
];

/// Registers the font as plotters' `sans-serif` (normal and bold). Call once per process.
pub fn register() -> anyhow::Result<()> {
    static DONE: std::sync::OnceLock<()> = std::sync::OnceLock::new();
    if DONE.get().is_some() {
        return Ok(());
    }
    let path = match std::env::var_os("IQRL_FONT") {
        Some(p) => PathBuf::from(p),
        None => match CANDIDATES.iter().map(PathBuf::from).find(|p| p.is_file()) {
            Some(p) => p,
            None => bail!(
                "no font for plot text: install Debian's fonts-dejavu-core (scripts/setup does) \
                 or set IQRL_FONT=/path/to/font.ttf"
            ),
        },
    };
    let bytes = std::fs::read(&path).with_context(|| format!("font {}", path.display()))?;
    // plotters keeps fonts for the life of the process.
    let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
    for style in [FontStyle::Normal, FontStyle::Bold] {
        plotters::style::register_font("sans-serif", style, bytes)
            .map_err(|_| anyhow::anyhow!("{} is not a TrueType font", path.display()))?;
    }
    let _ = DONE.set(());
    Ok(())
}
