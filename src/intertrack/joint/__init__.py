"""Joint stage: contacts from the per-frame reconstruction and contact-aware refinement."""
