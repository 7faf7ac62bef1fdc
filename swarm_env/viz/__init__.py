"""Pictures of engagements: frames and animations (``render``), self-contained HTML replays
(``replay``), survival curves and trajectory plots (``plots``)."""
