"""`gacqd view`: a live web page of a run and its archive (services.view.server), its page in static/."""
