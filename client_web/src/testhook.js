// The test hook: `window.dmpCoach` (what the page holds) and `window.dmpCoachWebcam` (the
// webcam panel), for the browser tests (tests/browser/). Only in the test build
// (`npm run build:test`, dist-test/) and the dev server: main.js installs it under the
// `__DMP_COACH_TEST_HOOK__` constant that vite.config.js defines, so the production bundle
// (`npm run build`, dist/) has none of it (test/testhook.test.js checks both).

import { pathView, stream } from './coach.js';
import { demonstrationState } from './demonstrations.js';
import { feedbackCount } from './feedback.js';
import { charts, onSocketMessage } from './session.js';
import { state } from './state.js';
import * as store from './store.js';

/** What the gesture stream and the session's socket did so far. */
function stats() {
  const c = stream.counts;
  return {
    telemetry: state.telemetryCount,
    gesturesSent: c.sent, // gesture messages the stream sent (points and releases)
    gesturePoints: c.points,
    gestureReleases: c.releases,
    gesturesAccepted: c.accepted,
    gesturesDropped: c.dropped,
    gestureHeld: c.held,
    gestureErrors: state.gestureErrors,
    gestureWs: stream.ws,
    gestureRole: stream.role,
    ws: state.ws.state,
    role: state.wsRole,
    feedback: feedbackCount(),
  };
}

/** Expose the page's parts on `window`; `webcam` is the webcam panel (pose/panel.js). */
export function installTestHook(webcam) {
  window.dmpCoachWebcam = webcam;
  window.dmpCoach = {
    chartsHub: charts,
    get charts() {
      return { joints: charts.joints, coupling: charts.coupling, omega: charts.omega };
    },
    pathView,
    stream,
    state,
    get demonstrations() {
      return demonstrationState();
    },
    store,
    /** Hand one message to the page as if the session's WebSocket had delivered it. */
    receive: (msg) => onSocketMessage(msg),
    get stats() {
      return stats();
    },
  };
}
