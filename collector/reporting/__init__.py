"""What localcal shows: console tables, the HTML report and its figures."""
