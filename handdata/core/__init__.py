"""The contracts every other part is written against: the column schema, the mano21 joints, the frame records,
camera geometry, masks, and the typed options of sources and runs. Nothing here reads a source file."""
