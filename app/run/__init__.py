"""The run engine's parts: the acquisition loop, the sinks, the safety supervisor, campaigns.

    loop.AcquisitionLoop   moves blocks from the DAQ to the sinks (it knows no sink by name)
    sinks                  recorder, detector, live view, analysis, simulator truth
    supervisor.Supervisor  owns the safe state: every way out of a run ends at 0 V
    campaign.run_campaign  a campaign's runs and operator steps, in order

app.engine puts them together (RunEngine, RunHandle); docs/experiments.md and
docs/reliability.md describe them for users.
"""
