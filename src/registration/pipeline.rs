//! TODO: filled by the registration issue (#4).
