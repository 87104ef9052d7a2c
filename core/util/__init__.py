"""Small services every part of core uses: atomic file writes, the shared CPU thread pool, memory
accounting and limits."""
