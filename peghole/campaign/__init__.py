"""Campaigns: many independent randomized trials, each a pure function of (config, seed), run on
local processes or a Ray cluster, stored as they finish, and reported like seed 000 sec. 5.2.

Modules: ``config`` (CampaignConfig), ``trials`` (the registry of trial kinds), ``store`` (the
append-only result store), ``execute`` (one trial inside a worker), ``runner`` (backends,
``run_campaign``), ``report`` (Table 2, Fig. 9, Fig. 11, report.html), ``cli``
(``campaign_command``). Nothing heavy is imported here: worker processes import this package
before they may import numpy or open3d.
"""

__all__ = ["CampaignConfig", "run_campaign", "write_report"]


def __getattr__(name: str):
    if name == "CampaignConfig":
        from peghole.campaign.config import CampaignConfig

        return CampaignConfig
    if name == "run_campaign":
        from peghole.campaign.runner import run_campaign

        return run_campaign
    if name == "write_report":
        from peghole.campaign.report import write_report

        return write_report
    raise AttributeError(name)
