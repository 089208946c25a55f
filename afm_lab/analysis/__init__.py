"""afm_lab.analysis"""
