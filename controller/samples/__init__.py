"""Sample recordings shipped with animaface (the demo speaks one)."""
