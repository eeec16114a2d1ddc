"""The column contract as JSON (frame.json, labels.json); a package only so that it installs with handdata."""
