"""``python -m ctl_data.cli ...`` runs ``ctl-data ...`` (the checkout's, whatever is installed)."""

from ctl_data.cli.data import data_app

if __name__ == "__main__":
    data_app(prog_name="ctl-data")
