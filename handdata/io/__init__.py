"""Reading untrusted source files (JSON, pickles, numpy files, images, paths they name) with errors that name the
file, and writing local files atomically."""
