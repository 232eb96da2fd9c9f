//! Image pyramids in world millimetres. TODO: registration issue (#4).
