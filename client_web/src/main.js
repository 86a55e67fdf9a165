// dmp-coach dashboard: robots and sessions, the Meshcat view, live plots, coaching by pointer,
// controls, and the connection state. Talks to the API of docs/architecture.md only.
//
// This entry point only wires the modules (client_web/README.md lists them): each owns its
// part of the page and its events; here they are started in order, then the polls.

import './style.css';
import { initActions, startOrPause } from './actions.js';
import { initBehaviours } from './behaviours.js';
import { initCoachView, pathView, release, setMode, setPlane, stream } from './coach.js';
import { initDemonstrations } from './demonstrations.js'; // issue 18
import { feedback } from './feedback.js';
import { READ_ONLY } from './lists.js';
import { pollLists } from './polling.js';
import { initWebcam } from './pose/panel.js'; // issue 10: webcam coaching
import { pollSession } from './session.js';
import { initSessionBar, renderSession } from './sessionbar.js';
import { initShare } from './share.js'; // issue 20, item 7
import { installShortcuts } from './shortcuts.js';
import { initListClicks, initStartForm } from './sidebar.js';
import { $, isCoach, state, token, view } from './state.js';
import { installTestHook } from './testhook.js';
import { initClaim } from './tokens.js';

initStartForm();
initDemonstrations();
initShare();
initListClicks();
initActions();
initBehaviours();
initClaim();
initCoachView();
initSessionBar();

installShortcuts({ startOrPause, release: () => release() });
document.addEventListener('refused-shortcut', () => {
  if (state.sid && !isCoach()) feedback(READ_ONLY, 'warn');
});

// Issue 10: webcam coaching (src/pose/): the panel streams skeleton gestures on the gesture
// stream; the pointer (or a typed gesture) has the field while it holds one.
const webcam = initWebcam($('#webcam'), {
  sessionId: () => state.sid, token, session: () => state.session, telemetry: () => state.telemetry,
  path: () => (state.paths ? state.paths.current : null), pathView,
  hold: (g) => stream.hold(g), release: () => stream.release(), busy: () => !!(pathView.pointer || state.typed),
});

setMode(view.mode === 'pull' ? 'pull' : 'push');
setPlane('xy', false);
renderSession();

pollLists();
pollSession();

// Only the test build (and the dev server) has the hook: vite.config.js defines the constant,
// and in the production bundle the branch and testhook.js are left out.
if (__DMP_COACH_TEST_HOOK__) installTestHook(webcam);
