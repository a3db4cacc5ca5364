// Timing for a sim widget: how often slider moves are sent, and when the canvas repaints.

/** Calls `flush()` at most every `ms` while `poke()` is called; `now()` flushes at once. */
export class Throttle {
  constructor(ms, flush) {
    this.ms = ms;
    this.flush = flush;
    this.timer = null;
    this.last = -Infinity;
  }

  poke(immediate = false) {
    const wait = this.last + this.ms - performance.now();
    if (immediate || wait <= 0) { this.now(); return; }
    if (!this.timer) this.timer = setTimeout(() => this.now(), wait);
  }

  now() {
    clearTimeout(this.timer);
    this.timer = null;
    this.last = performance.now();
    this.flush();
  }

  cancel() { clearTimeout(this.timer); this.timer = null; }
}

/**
 * Repaints on the next animation frame after `invalidate()`. While the element is out of
 * view it repaints at most once a second (it still streams, and is current when scrolled
 * back or printed).
 */
export class Painter {
  constructor(el, paint) {
    this.paint = paint;
    this.dirty = true;
    this.visible = true;
    this.painted = false;
    this.rafId = 0;
    this.idleTimer = 0;
    this.observer = new IntersectionObserver((entries) => {
      this.visible = entries.some((e) => e.isIntersecting);
      if (this.visible) { clearTimeout(this.idleTimer); this.idleTimer = 0; this.schedule(); }
    });
    this.observer.observe(el);
  }

  invalidate() { this.dirty = true; this.schedule(); }

  schedule() {
    if (this.rafId || !this.dirty) return;
    if (!this.visible && this.painted) {
      if (!this.idleTimer) this.idleTimer = setTimeout(() => { this.idleTimer = 0; this.frame(); }, 1000);
      return;
    }
    this.frame();
  }

  frame() {
    if (this.rafId) return;
    this.rafId = requestAnimationFrame(() => {
      this.rafId = 0;
      if (!this.dirty) return;
      this.dirty = false;
      this.painted = true;
      this.paint();
    });
  }

  stop() {
    this.observer.disconnect();
    cancelAnimationFrame(this.rafId);
    clearTimeout(this.idleTimer);
  }
}
