// Drawing at a bounded rate, and only when something changed.
//
// A requestAnimationFrame loop that asks for its next frame every time makes the browser run
// a frame at every display refresh even when nothing changed: style, layout, paint and commit
// on the page's main thread, 60 times a second. Beside a Meshcat view on a loaded laptop that
// main thread is what the coach's pointer events wait for. `throttledDraw(draw, minMs)`
// returns `request()`: after a change, one animation frame is asked for, no sooner than
// `minMs` after the last draw; further requests until then are folded into it.

export function throttledDraw(draw, minMs) {
  let frame = 0;
  let timer = 0;
  let last = -Infinity;
  const run = (now) => {
    frame = 0;
    last = now;
    draw();
  };
  return function request() {
    if (frame || timer) return;
    const wait = minMs - (performance.now() - last);
    if (wait > 0) {
      timer = setTimeout(() => {
        timer = 0;
        frame = requestAnimationFrame(run);
      }, wait);
    } else {
      frame = requestAnimationFrame(run);
    }
  };
}
