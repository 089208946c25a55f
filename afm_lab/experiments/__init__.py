"""afm_lab.experiments"""
